//! The study's authors' image orientation (`conventions: authors`): their image models see
//! the harness's images mirrored along their width ([`mirror_width`]). The wrapper hands the
//! wrapped model every frame so mirrored and mirrors its predictions back, so that weights
//! trained by the authors' code predict there what they predicted in it, and the scores stay
//! comparable with every other model's. Training under it mirrors the frames alike (the
//! losses are means, unchanged by the mirroring).

use super::model::{Model, ModelInfo};
use crate::data::image::mirror_width;
use crate::data::Batch;
use crate::nn::Mode;
use crate::spec::LossKind;
use candle_core::{Result, Tensor};

/// An image model fed the authors' orientation.
pub struct AuthorsImages {
    inner: Box<dyn Model>,
}

impl AuthorsImages {
    /// Wraps `inner`, an image model that the authors fed mirrored images.
    pub fn new(inner: Box<dyn Model>) -> Self {
        AuthorsImages { inner }
    }
}

/// `batch` with every frame mirrored.
fn mirrored(batch: &Batch) -> Result<Batch> {
    Ok(Batch { frames: mirror_width(&batch.frames)?, ..batch.clone() })
}

impl Model for AuthorsImages {
    fn info(&self) -> &ModelInfo {
        self.inner.info()
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        self.forward_sample(batch, mode, 0)
    }

    fn forward_sample(&self, batch: &Batch, mode: Mode, sample: u64) -> Result<Tensor> {
        mirror_width(&self.inner.forward_sample(&mirrored(batch)?, mode, sample)?)
    }

    fn varmap(&self) -> Option<&candle_nn::VarMap> {
        self.inner.varmap()
    }

    fn training_loss(&self, batch: &Batch, kind: LossKind) -> Result<Tensor> {
        self.inner.training_loss(&mirrored(batch)?, kind)
    }

    fn set_training_step(&self, step: u64) {
        self.inner.set_training_step(step)
    }

    fn unused_checkpoint_entries(&self) -> Vec<(String, Vec<usize>)> {
        self.inner.unused_checkpoint_entries()
    }

    fn authors_images_mirrored(&self) -> bool {
        true
    }

    /// The weights as held: the wrapped model has learned or loaded them in the authors'
    /// orientation.
    fn authors_weights(&self, named: Vec<(String, Tensor)>) -> anyhow::Result<Vec<(String, Tensor)>> {
        Ok(named)
    }
}

//! The residual option of every trained model (`options: { residual: true }`): the model's
//! output is read as the change from the last context frame, which is added back,
//! x̂_{c-1+j} = x_{c-1} + f(window)_j. A model whose output starts at zero therefore starts
//! as persistence, and learns only what persistence misses.
//!
//! The wrapped model is unchanged inside: a recurrent model still feeds its own outputs (now
//! changes) back as its inputs over the horizon, and a model with an output of its own shape
//! (PMN's M + x_i) keeps it. In training its objective sees the horizon frames as changes
//! from x_{c-1} too (a model whose loss differs from the horizon loss, SVG's KL term or
//! CDNA's every-step loss, keeps it, on those changes), so that the loss of f against the
//! changes is the loss of x̂ against the frames.

use super::model::{Model, ModelInfo};
use crate::data::Batch;
use crate::nn::Mode;
use crate::spec::LossKind;
use candle_core::{Result, Tensor};

/// A trained model predicting the change from the last context frame.
pub struct Residual {
    inner: Box<dyn Model>,
    info: ModelInfo,
}

impl Residual {
    /// Wraps `inner`, which must have trainable variables; its info says `residual` and its
    /// table name gains " (residual)".
    pub fn new(inner: Box<dyn Model>) -> anyhow::Result<Self> {
        let mut info = inner.info().clone();
        anyhow::ensure!(
            inner.varmap().is_some(),
            "options of model {}: residual: only a model with trainable parameters can be residual; {} has none",
            info.name,
            info.name
        );
        info.display_name = format!("{} (residual)", info.display_name);
        info.residual = true;
        Ok(Residual { inner, info })
    }
}

/// The last context frame of every window, `[B, 1, ...]`.
fn last_frame(batch: &Batch) -> Result<Tensor> {
    batch.frames.narrow(1, batch.context - 1, 1)
}

/// `batch` with its horizon frames replaced by their change from the last context frame.
fn as_changes(batch: &Batch) -> Result<Batch> {
    let changes = batch.target()?.broadcast_sub(&last_frame(batch)?)?;
    Ok(Batch { frames: Tensor::cat(&[batch.context_frames()?, changes], 1)?, ..batch.clone() })
}

impl Model for Residual {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        self.forward_sample(batch, mode, 0)
    }

    fn forward_sample(&self, batch: &Batch, mode: Mode, sample: u64) -> Result<Tensor> {
        let change = match mode {
            // Training-time passes may read the horizon frames (a posterior): as changes.
            Mode::Train => self.inner.forward_sample(&as_changes(batch)?, mode, sample)?,
            Mode::Eval => self.inner.forward_sample(batch, mode, sample)?,
        };
        change.broadcast_add(&last_frame(batch)?)
    }

    fn varmap(&self) -> Option<&candle_nn::VarMap> {
        self.inner.varmap()
    }

    fn training_loss(&self, batch: &Batch, kind: LossKind) -> Result<Tensor> {
        self.inner.training_loss(&as_changes(batch)?, kind)
    }

    fn set_training_step(&self, step: u64) {
        self.inner.set_training_step(step)
    }

    fn unused_checkpoint_entries(&self) -> Vec<(String, Vec<usize>)> {
        self.inner.unused_checkpoint_entries()
    }

    /// None: the authors' models are not residual.
    fn authors_weights(&self, _named: Vec<(String, Tensor)>) -> anyhow::Result<Vec<(String, Tensor)>> {
        anyhow::bail!(
            "model {}: a residual model has no authors' class; export it with --conventions harness",
            self.info.name
        )
    }
}

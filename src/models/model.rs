//! The model interface: the [`Model`] trait, what a model is ([`ModelInfo`]), and what a
//! constructor gets ([`ModelConfig`]).

use crate::data::{Batch, Representation, WindowRef};
use crate::nn::fast::FastRecurrent;
use crate::nn::loss;
use crate::nn::{Mode, ParamStore};
pub use crate::spec::Conventions;
use crate::spec::LossKind;
use candle_core::{Device, Result, Tensor};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The feature flags of the study's first table (STUDY §4).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
pub struct Features {
    /// Conditioned on the robot's actions.
    pub action_conditioned: bool,
    /// Predicts by moving pixels (optical flow).
    pub optical_flow: bool,
    /// Draws random latents.
    pub stochastic: bool,
    /// Works on tactile images.
    pub image: bool,
    /// Works on the taxel vector.
    pub linear: bool,
    /// Has an encoder-decoder structure.
    pub encoder_decoder: bool,
}

/// A model's study training settings (STUDY §5), before spec overrides.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct TrainingDefaults {
    /// Loss over the horizon predictions.
    pub loss: LossKind,
    /// Maximum epochs.
    pub epochs: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Windows per batch.
    pub batch_size: usize,
}

impl Default for TrainingDefaults {
    fn default() -> Self {
        TrainingDefaults { loss: LossKind::L1, epochs: 50, learning_rate: 1e-3, batch_size: 32 }
    }
}

/// What a model is: the facts `list` and table 1 show.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelInfo {
    /// Registered name, as written in specs.
    pub name: String,
    /// Name in tables (the study's spelling, e.g. `PMN-AC`).
    pub display_name: String,
    /// How it sees frames.
    pub representation: Representation,
    /// Table 1 flags.
    pub features: Features,
    /// Number of trainable scalars.
    pub parameters: usize,
    /// Whether it can roll out past the horizon it was built for.
    pub extends_horizon: bool,
    /// Study training settings.
    pub training: TrainingDefaults,
    /// Whether the model predicts the change from the last context frame, which the harness
    /// adds back (`options: { residual: true }`; see [`Registry::build`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub residual: bool,
}

/// The windows a model fitted in closed form ([`Model::fit_closed_form`]) learns from: the
/// cell's train windows and its validation windows, and how to batch them.
pub struct FitWindows<'a> {
    /// Train windows (validation ones excluded).
    pub train: &'a [WindowRef],
    /// Validation windows, for choosing hyperparameters.
    pub val: &'a [WindowRef],
    /// Windows per batch.
    pub batch_size: usize,
    /// The cell's loss, for validation scores.
    pub loss: LossKind,
    /// Builds the batch of some windows, in the model's representation.
    pub make_batch: &'a dyn Fn(&[WindowRef]) -> Result<Batch>,
}

/// What a closed-form fit ([`Model::fit_closed_form`]) did, for the record's `training`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedFormFit {
    /// The method, in words (e.g. "closed-form ridge regression").
    pub method: String,
    /// Whatever else the model reports of its fit (chosen hyperparameters, losses, sizes).
    #[serde(flatten)]
    pub details: serde_json::Map<String, serde_json::Value>,
}

/// The file in which the study's authors' code keeps a model's weights ([`Model::authors_format`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AuthorsFormat {
    /// A PyTorch state dict, `model.load_state_dict(torch.load(path))` (`<cell>.pt`).
    TorchStateDict,
    /// Chainer's `serializers.save_npz`, read by `serializers.load_npz(path, model)`: one
    /// array per parameter by its link path, `enc0/W` (`<cell>.npz`).
    ChainerNpz,
}

/// Everything a constructor needs to build a model for one cell.
#[derive(Debug, Clone)]
pub struct ModelConfig {
    /// Context frames c.
    pub context: usize,
    /// Predicted frames h.
    pub horizon: usize,
    /// Values per pose (6, or 9 with `angles: sincos`).
    pub pose_dim: usize,
    /// Seed for weight initialisation and sampling.
    pub seed: u64,
    /// Where tensors live.
    pub device: Device,
    /// Model-specific options from the spec (`models[i].options`).
    pub options: serde_yaml_ng::Mapping,
    /// Whose conventions the model follows (`models[i].conventions`).
    pub conventions: Conventions,
}

impl ModelConfig {
    /// An error naming `model` and the option when the spec gives options to a model that
    /// takes none (a misspelt or misplaced key is never silently ignored).
    pub fn no_options(&self, model: &str) -> anyhow::Result<()> {
        let Some(key) = self.options.keys().next() else { return Ok(()) };
        let key = key.as_str().map_or_else(|| format!("{key:?}"), str::to_string);
        anyhow::bail!("options of model {model}: unknown option `{key}`: {model} takes no options")
    }

    /// An empty parameter store for the model: draws follow from [`ModelConfig::seed`], on
    /// [`ModelConfig::device`].
    pub fn param_store(&self) -> ParamStore {
        ParamStore::new(self.seed, &self.device)
    }

    /// The study's configuration: c = 10, h = 10, 6-D poses, seed 42, CPU.
    pub fn study() -> Self {
        ModelConfig {
            context: 10,
            horizon: 10,
            pose_dim: 6,
            seed: 42,
            device: Device::Cpu,
            options: Default::default(),
            conventions: Conventions::Harness,
        }
    }
}

/// `named` with every 4-D tensor (a convolution's or transposed convolution's kernel)
/// mirrored along its last axis, its width. A net of same-padded odd convolutions, 2×2
/// pooling, nearest upsampling and 4×4 stride-2 (transposed) convolutions with padding 1 on
/// even sides, whose linear layers see no flattened space, then gives on mirrored images the
/// mirror of what it gave on the images: the weights of a model trained on the harness's
/// images, for the authors' mirrored ones.
pub fn mirror_kernels(named: Vec<(String, Tensor)>) -> Result<Vec<(String, Tensor)>> {
    named
        .into_iter()
        .map(|(name, t)| {
            let t = if t.rank() == 4 { crate::data::image::mirror_width(&t)? } else { t };
            Ok((name, t))
        })
        .collect()
}

/// Reads a model's `options` mapping into `T` (use `#[serde(deny_unknown_fields)]` on `T`
/// so a misspelt option is an error that names the model).
pub fn parse_options<T: DeserializeOwned>(cfg: &ModelConfig, model: &str) -> anyhow::Result<T> {
    serde_yaml_ng::from_value(serde_yaml_ng::Value::Mapping(cfg.options.clone()))
        .map_err(|e| anyhow::anyhow!("options of model {model}: {e}"))
}

/// A tactile predictor: from a window's context frames and all its poses to the horizon.
pub trait Model: Send + Sync {
    /// What the model is.
    fn info(&self) -> &ModelInfo;

    /// Predicts the `h` horizon frames of every window: `[B, h, ...]` in the model's
    /// representation. In [`Mode::Eval`] it must not read the horizon frames of `batch`.
    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor>;

    /// Sample `sample` (0, 1, ...) of a stochastic model's predictions, shaped as
    /// [`Model::forward`]'s; the same `sample` of the same window always gives the same
    /// values. Deterministic models ignore `sample` (the default calls `forward`).
    fn forward_sample(&self, batch: &Batch, mode: Mode, sample: u64) -> Result<Tensor> {
        let _ = sample;
        self.forward(batch, mode)
    }

    /// The trainable variables, or `None` for a model that needs no training.
    fn varmap(&self) -> Option<&candle_nn::VarMap> {
        None
    }

    /// Fits a model that learns without gradient steps (a closed-form solution) on
    /// `windows`; returns what it did, for the record (`training`). `None` (the default): the
    /// model is not fitted so. The fitted values live in [`Model::fitted_vars`].
    fn fit_closed_form(&self, windows: &FitWindows) -> Option<anyhow::Result<ClosedFormFit>> {
        let _ = windows;
        None
    }

    /// The variables a closed-form fit sets (saved with the cell like trained weights, and
    /// loaded back by the streaming predictor); `None` for other models.
    fn fitted_vars(&self) -> Option<&candle_nn::VarMap> {
        None
    }

    /// The scalar the trainer minimises on one batch. By default `kind` over the horizon
    /// predictions of a [`Mode::Train`] forward pass; a model whose objective differs (a KL
    /// term, every rollout step) overrides it.
    fn training_loss(&self, batch: &Batch, kind: LossKind) -> Result<Tensor> {
        loss::horizon_loss(kind, &self.forward(batch, Mode::Train)?, &batch.target()?)
    }

    /// Tells the model how many optimiser steps training has taken before the next batch
    /// (the trainer calls it before every batch, counting across resumed sessions). Models
    /// whose training depends on it (CDNA's scheduled sampling) keep it; others ignore it.
    fn set_training_step(&self, _step: u64) {}

    /// Entries that the study's own saved module holds beside this model's variables and that
    /// its forward pass never uses, by name and shape (the PMN family's `encoder`): importing
    /// a checkpoint accepts them and lists them as ignored. Batch norm's `num_batches_tracked`
    /// counters are accepted for every model without being listed here. Empty by default.
    fn unused_checkpoint_entries(&self) -> Vec<(String, Vec<usize>)> {
        Vec::new()
    }

    /// Whether the study's authors' code feeds this model its images mirrored along their
    /// width (taxel column k%4 at 3 − k%4: their frames are `np.rot90` of the resized grid,
    /// permuted (1, 0, 4, 3, 2) by their trainers). Under `conventions: authors` the registry
    /// then wraps the model so that it sees their images and gives its predictions back in
    /// the harness's orientation, and `export` mirrors its kernels. `false` by default.
    fn authors_images_mirrored(&self) -> bool {
        false
    }

    /// How the study's authors' code saves and loads this model's weights, the file `export`
    /// writes in their conventions: a PyTorch state dict by default.
    fn authors_format(&self) -> AuthorsFormat {
        AuthorsFormat::TorchStateDict
    }

    /// The model's weights `named` (its variables by name) as the study's authors' classes
    /// take them, for `export`. By default: a taxel model's as they are (its conventions are
    /// the authors'); those of a model the authors fed mirrored images
    /// ([`Model::authors_images_mirrored`]) with every convolution kernel mirrored along its
    /// width ([`mirror_kernels`]); any other image model's are an error.
    fn authors_weights(&self, named: Vec<(String, Tensor)>) -> anyhow::Result<Vec<(String, Tensor)>> {
        let info = self.info();
        if self.authors_images_mirrored() {
            return Ok(mirror_kernels(named)?);
        }
        anyhow::ensure!(
            info.representation == Representation::Taxels,
            "model {}: its weights have no form in the authors' conventions here; export them with \
             --conventions harness",
            info.name
        );
        Ok(named)
    }

    /// A dedicated inference path for a recurrent model driven by the shared rollout: its
    /// step on plain f32 buffers, with a copy of the current weights
    /// ([`FastRecurrent`]). `None` (the default): the model is served through
    /// [`Model::forward`].
    fn fast_recurrent(&self) -> Option<anyhow::Result<Box<dyn FastRecurrent>>> {
        None
    }
}

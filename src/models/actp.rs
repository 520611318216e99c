//! ACTP (STUDY §4), the study's action-conditioned tactile predictor, as in its PyTorch code:
//! LSTM1 48 → H on the input frame; tile = [action, state] repeated 4× (8·P values);
//! LSTM2 (H + 8·P) → H on concat(LSTM1 out, tile); concat(LSTM2 out, input frame) →
//! FC (H + 48) → H, tanh → FC H → 48, tanh. H = 200 in the study (option `hidden`).
//! Driven by the shared [`rollout`](super::rollout::rollout).

use super::layers::{parse_options, BoundLinear, BoundLstm, Linear, Lstm, LstmState, ParamStore};
use super::rollout::{rollout, RecurrentCell};
use super::{Batch, Features, Mode, Model, ModelConfig, ModelInfo, Representation, TrainingDefaults};
use crate::data::TACTILE_DIM;
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use serde::Deserialize;

/// How many times [action, state] is repeated in the tile fed to LSTM2.
const TILE_REPEATS: usize = 4;

/// Options of `actp`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActpOptions {
    /// Hidden size of both LSTMs and of the first FC layer (study: 200).
    #[serde(default = "default_hidden")]
    hidden: usize,
}

fn default_hidden() -> usize {
    200
}

/// The ACTP model. Parameter names follow the PyTorch module: `lstm1.*`, `lstm2.*`,
/// `fc1.*`, `fc2.*`.
pub struct Actp {
    info: ModelInfo,
    lstm1: Lstm,
    lstm2: Lstm,
    fc1: Linear,
    fc2: Linear,
    varmap: VarMap,
}

impl Actp {
    /// Builds the model for `cfg.pose_dim` (tile 8·P) and option `hidden`, weights drawn from
    /// `cfg.seed` in the order lstm1, lstm2, fc1, fc2.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        let opts: ActpOptions = parse_options(cfg, "actp")?;
        anyhow::ensure!(opts.hidden > 0, "options of model actp: hidden must be positive");
        let hidden = opts.hidden;
        let tile = TILE_REPEATS * 2 * cfg.pose_dim;
        let mut p = ParamStore::for_config(cfg);
        let lstm1 = Lstm::new(&mut p, "lstm1", TACTILE_DIM, hidden)?;
        let lstm2 = Lstm::new(&mut p, "lstm2", hidden + tile, hidden)?;
        let fc1 = Linear::new(&mut p, "fc1", hidden + TACTILE_DIM, hidden)?;
        let fc2 = Linear::new(&mut p, "fc2", hidden, TACTILE_DIM)?;
        let info = ModelInfo {
            name: "actp".into(),
            display_name: "ACTP".into(),
            representation: Representation::Taxels,
            features: Features { action_conditioned: true, linear: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::Mse, epochs: 50, learning_rate: 1e-3, batch_size: 32 },
        };
        Ok(Actp { info, lstm1, lstm2, fc1, fc2, varmap: p.into_varmap() })
    }
}

/// ACTP's layers bound for one forward pass.
struct ActpCell {
    lstm1: BoundLstm,
    lstm2: BoundLstm,
    fc1: BoundLinear,
    fc2: BoundLinear,
}

impl RecurrentCell for ActpCell {
    type State = (LstmState, LstmState);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((LstmState::zero(), LstmState::zero()))
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let (h1, s1) = self.lstm1.step(x, &s.0)?;
        // concat(h1, tile) with tile = [action, state] × 4, in one copy.
        let mut parts = vec![h1];
        for _ in 0..TILE_REPEATS {
            parts.push(action.clone());
            parts.push(state_pose.clone());
        }
        let (h2, s2) = self.lstm2.step(&Tensor::cat(&parts, 1)?, &s.1)?;
        let hidden = self.fc1.forward(&Tensor::cat(&[&h2, x], 1)?)?.tanh()?;
        let y = self.fc2.forward(&hidden)?.tanh()?;
        Ok((y, (s1, s2)))
    }
}

impl Model for Actp {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let cell = ActpCell {
            lstm1: self.lstm1.bind(mode)?,
            lstm2: self.lstm2.bind(mode)?,
            fc1: self.fc1.bind(mode)?,
            fc2: self.fc2.bind(mode)?,
        };
        rollout(&cell, batch)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}

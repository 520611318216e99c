//! ACTP (STUDY §4), the study's action-conditioned tactile predictor, as in its PyTorch code:
//! LSTM1 48 → H on the input frame; tile = [action, state] repeated 4× (8·P values);
//! LSTM2 (H + 8·P) → H on concat(LSTM1 out, tile); concat(LSTM2 out, input frame) →
//! FC (H + 48) → H, tanh → FC H → 48, tanh. H = 200 in the study (option `hidden`).
//! Driven by the shared [`rollout`](crate::nn::rollout::rollout) on a GPU; on the CPU the whole
//! rollout is one operation with a hand-written gradient ([`crate::ops::actp_rollout`]), which
//! spreads a training step over every core. [`Model::fast_recurrent`] gives that operation's
//! step on plain f32 buffers ([`ActpStep`]) to the streaming predictor.

use super::model::{parse_options, Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::TACTILE_DIM;
use crate::data::{Batch, Representation};
use crate::nn::fast::FastRecurrent;
use crate::nn::{rollout, weight_for, BoundLinear, BoundLstm, Linear, Lstm, LstmState, Mode, RecurrentCell};
use crate::ops::actp_rollout::{actp_rollout, ActpStep, TILE_REPEATS};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use serde::Deserialize;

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
    /// Values per pose P (the tile holds 8·P).
    pose_dim: usize,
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
        let mut p = cfg.param_store();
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
            residual: false,
        };
        Ok(Actp { info, lstm1, lstm2, fc1, fc2, pose_dim: cfg.pose_dim, varmap: p.into_varmap() })
    }

    /// The twelve parameters in the rollout operation's order (lstm1, lstm2: weight_ih,
    /// weight_hh, bias_ih, bias_hh; fc1, fc2: weight, bias), as a forward pass in `mode` uses
    /// them.
    fn parameters(&self, mode: Mode) -> [Tensor; 12] {
        let [a, b, c, d] = self.lstm1.parameters();
        let [e, f, g, h] = self.lstm2.parameters();
        let ([i, j], [k, l]) = (self.fc1.parameters(), self.fc2.parameters());
        [a, b, c, d, e, f, g, h, i, j, k, l].map(|t| weight_for(t, mode))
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
        if crate::ops::path::fast(&batch.frames) {
            return actp_rollout(&self.parameters(mode).each_ref(), batch);
        }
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

    fn fast_recurrent(&self) -> Option<anyhow::Result<Box<dyn FastRecurrent>>> {
        let step = ActpStep::new(&self.parameters(Mode::Eval).each_ref(), self.pose_dim);
        Some(step.map(|s| Box::new(s) as Box<dyn FastRecurrent>).map_err(Into::into))
    }
}

/// The streaming predictor's step: the rollout operation's own (a copy of the weights taken
/// when it is built).
impl FastRecurrent for ActpStep {
    fn frame_len(&self) -> usize {
        TACTILE_DIM
    }

    fn pose_len(&self) -> usize {
        ActpStep::pose_len(self)
    }

    fn state_len(&self) -> usize {
        ActpStep::state_len(self)
    }

    fn reserve(&mut self, rows: usize) {
        ActpStep::reserve(self, rows)
    }

    fn step(&mut self, x: &[f32], action: &[f32], state_pose: &[f32], state: &mut [f32], out: &mut [f32]) {
        ActpStep::step(self, x, action, state_pose, state, out)
    }
}

#[cfg(test)]
mod tests {
    use super::{Actp, ActpCell};
    use crate::data::Batch;
    use crate::models::model::{Model, ModelConfig};
    use crate::nn::{rollout, Mode, ParamStore};
    use candle_core::{Device, Tensor};

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    /// The largest difference between `a` and `b`, relative to the largest magnitude of `b`.
    fn relative_diff(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b) = (values(a), values(b));
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max) / scale
    }

    /// ACTP with hidden size 12, and `b` random windows of 4 + 3 frames with weights for a
    /// loss Σ w·ŷ.
    fn setup(b: usize) -> (Actp, Batch, Tensor) {
        let cfg = ModelConfig {
            context: 4,
            horizon: 3,
            options: serde_yaml_ng::from_str("{ hidden: 12 }").unwrap(),
            ..ModelConfig::study()
        };
        let model = Actp::new(&cfg).unwrap();
        let mut p = ParamStore::new(5, &Device::Cpu);
        let frames = p.normal("frames", &[b, 7, 48], 0.0, 0.5).unwrap();
        let poses = p.normal("poses", &[b, 7, 6], 0.0, 0.5).unwrap();
        let w = p.normal("w", &[b, 3, 48], 0.0, 1.0).unwrap();
        (model, Batch { frames, poses, context: 4, horizon: 3 }, w)
    }

    /// The operation against the step-by-step rollout of [`ActpCell`] (candle's matrix
    /// products and the fused gate operations), over two slices of windows (16 + 4):
    /// predictions and the gradient of every parameter.
    #[test]
    fn the_operation_equals_the_step_by_step_rollout() {
        let (model, batch, w) = setup(20);
        let fused = model.forward(&batch, Mode::Train).unwrap();
        let cell = ActpCell {
            lstm1: model.lstm1.bind(Mode::Train).unwrap(),
            lstm2: model.lstm2.bind(Mode::Train).unwrap(),
            fc1: model.fc1.bind(Mode::Train).unwrap(),
            fc2: model.fc2.bind(Mode::Train).unwrap(),
        };
        let steps = rollout(&cell, &batch).unwrap();
        assert_eq!(fused.dims(), &[20, 3, 48]);
        assert!(relative_diff(&fused, &steps) < 1e-5, "predictions differ by {}", relative_diff(&fused, &steps));
        let g1 = (&fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&steps * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let data = model.varmap.data().lock().unwrap();
        for (name, v) in data.iter() {
            let (a, b) = (g1.get(v.as_tensor()).expect("gradient"), g2.get(v.as_tensor()).expect("gradient"));
            assert!(relative_diff(a, b) < 1e-4, "gradient of {name} differs by {}", relative_diff(a, b));
        }
        assert_eq!(data.len(), 12, "every parameter checked");
    }

    /// Predictions and gradients over three slices (16 + 16 + 8) are the same bits at 1 and
    /// at 2 threads.
    #[test]
    fn the_thread_count_changes_no_bit() {
        let (model, batch, w) = setup(40);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let y = model.forward(&batch, Mode::Train).unwrap();
                let grads = (&y * &w).unwrap().sum_all().unwrap().backward().unwrap();
                let data = model.varmap.data().lock().unwrap();
                let mut bits: Vec<u32> = values(&y).iter().map(|v| v.to_bits()).collect();
                for v in data.values() {
                    bits.extend(values(grads.get(v.as_tensor()).unwrap()).iter().map(|v| v.to_bits()));
                }
                bits
            })
        };
        assert_eq!(run(1), run(2));
    }

    /// In evaluation the operation reads only the context frames, as the rollout does.
    #[test]
    fn evaluation_reads_only_the_context_frames() {
        let (model, batch, _) = setup(3);
        let blanked = Batch {
            frames: Tensor::cat(
                &[
                    batch.frames.narrow(1, 0, 4).unwrap(),
                    Tensor::zeros((3, 3, 48), candle_core::DType::F32, &Device::Cpu).unwrap(),
                ],
                1,
            )
            .unwrap(),
            ..batch.clone()
        };
        let (a, b) = (model.forward(&batch, Mode::Eval).unwrap(), model.forward(&blanked, Mode::Eval).unwrap());
        assert_eq!(values(&a), values(&b));
    }
}

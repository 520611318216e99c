//! ACTP (STUDY §4), the study's action-conditioned tactile predictor, as in its PyTorch code:
//! LSTM1 48 → H on the input frame; tile = [action, state] repeated 4× (8·P values);
//! LSTM2 (H + 8·P) → H on concat(LSTM1 out, tile); concat(LSTM2 out, input frame) →
//! FC (H + 48) → H, tanh → FC H → 48, tanh. H = 200 in the study (option `hidden`).
//! Driven by the shared [`rollout`](crate::nn::rollout::rollout) on a GPU; on the CPU the whole
//! rollout is one operation with a hand-written gradient ([`crate::ops::actp_rollout`]), which spreads a
//! training step over every core. [`Model::fast_recurrent`] gives the same step on plain f32
//! buffers ([`ActpFast`]) for the streaming predictor.

use super::model::{parse_options, Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::TACTILE_DIM;
use crate::data::{Batch, Representation};
use crate::nn::fast::{FastLinear, FastLstm, FastRecurrent};
use crate::nn::{rollout, weight_for, BoundLinear, BoundLstm, Linear, Lstm, LstmState, Mode, RecurrentCell};
use crate::ops::actp_rollout::{actp_rollout, TILE_REPEATS};
use crate::ops::fastmath::tanh_in_place;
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
        if crate::ops::path::fast(&batch.frames) {
            let [a, b, c, d] = self.lstm1.parameters();
            let [e, f, g, h] = self.lstm2.parameters();
            let ([i, j], [k, l]) = (self.fc1.parameters(), self.fc2.parameters());
            let params = [a, b, c, d, e, f, g, h, i, j, k, l].map(|t| weight_for(t, mode));
            let params = params.each_ref();
            return actp_rollout(&params, batch);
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
        Some(ActpFast::new(&self.varmap).map(|f| Box::new(f) as Box<dyn FastRecurrent>))
    }
}

/// ACTP's step on plain f32 buffers (a copy of the weights taken when it is built): the same
/// layers and order as [`ActpCell::step`]. A window's state is `[h1, c1, h2, c2]`, 4·H values.
pub struct ActpFast {
    lstm1: FastLstm,
    lstm2: FastLstm,
    fc1: FastLinear,
    fc2: FastLinear,
    pose_dim: usize,
    /// Scratch, `rows ×` gates (4H), LSTM2 input (H + 8P), FC1 input (H + 48), FC1 output (H).
    gates: Vec<f32>,
    in2: Vec<f32>,
    in3: Vec<f32>,
    hidden: Vec<f32>,
    tanh_c: Vec<f32>,
}

impl ActpFast {
    /// Copies ACTP's weights from `varmap` (names as in [`Actp`]).
    pub fn new(varmap: &VarMap) -> anyhow::Result<Self> {
        let lstm1 = FastLstm::from_varmap(varmap, "lstm1")?;
        let lstm2 = FastLstm::from_varmap(varmap, "lstm2")?;
        let fc1 = FastLinear::from_varmap(varmap, "fc1")?;
        let fc2 = FastLinear::from_varmap(varmap, "fc2")?;
        let hd = lstm1.hidden();
        let tile = lstm2.in_dim().checked_sub(hd).filter(|t| t % (2 * TILE_REPEATS) == 0);
        let Some(tile) = tile else { anyhow::bail!("fast ACTP: lstm2 takes {} inputs, not H + 8·P", lstm2.in_dim()) };
        anyhow::ensure!(
            lstm1.in_dim() == TACTILE_DIM
                && lstm2.hidden() == hd
                && fc1.in_dim() == hd + TACTILE_DIM
                && fc2.out_dim() == TACTILE_DIM,
            "fast ACTP: layer sizes do not fit together"
        );
        let mut fast = ActpFast {
            lstm1,
            lstm2,
            fc1,
            fc2,
            pose_dim: tile / (2 * TILE_REPEATS),
            gates: Vec::new(),
            in2: Vec::new(),
            in3: Vec::new(),
            hidden: Vec::new(),
            tanh_c: vec![0.0; hd],
        };
        fast.reserve(1);
        Ok(fast)
    }
}

impl FastRecurrent for ActpFast {
    fn frame_len(&self) -> usize {
        TACTILE_DIM
    }

    fn pose_len(&self) -> usize {
        self.pose_dim
    }

    fn state_len(&self) -> usize {
        4 * self.lstm1.hidden()
    }

    fn reserve(&mut self, rows: usize) {
        let hd = self.lstm1.hidden();
        let grow = |v: &mut Vec<f32>, n: usize| {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        };
        grow(&mut self.gates, rows * 4 * hd);
        grow(&mut self.in2, rows * self.lstm2.in_dim());
        grow(&mut self.in3, rows * self.fc1.in_dim());
        grow(&mut self.hidden, rows * hd);
    }

    fn step(&mut self, x: &[f32], action: &[f32], state_pose: &[f32], state: &mut [f32], out: &mut [f32]) {
        let (hd, p, d) = (self.lstm1.hidden(), self.pose_dim, TACTILE_DIM);
        let rows = x.len() / d;
        self.reserve(rows);
        let s = 4 * hd;
        self.lstm1.step(x, d, rows, state, s, (0, hd), &mut self.gates, &mut self.tanh_c);
        let w2 = self.lstm2.in_dim();
        for r in 0..rows {
            let row = &mut self.in2[r * w2..(r + 1) * w2];
            row[..hd].copy_from_slice(&state[r * s..r * s + hd]);
            for rep in 0..TILE_REPEATS {
                let at = hd + rep * 2 * p;
                row[at..at + p].copy_from_slice(&action[r * p..(r + 1) * p]);
                row[at + p..at + 2 * p].copy_from_slice(&state_pose[r * p..(r + 1) * p]);
            }
        }
        self.lstm2.step(&self.in2, w2, rows, state, s, (2 * hd, 3 * hd), &mut self.gates, &mut self.tanh_c);
        let w3 = self.fc1.in_dim();
        for r in 0..rows {
            let row = &mut self.in3[r * w3..(r + 1) * w3];
            row[..hd].copy_from_slice(&state[r * s + 2 * hd..r * s + 3 * hd]);
            row[hd..].copy_from_slice(&x[r * d..(r + 1) * d]);
        }
        self.fc1.forward(&self.in3, w3, rows, &mut self.hidden);
        tanh_in_place(&mut self.hidden[..rows * hd]);
        self.fc2.forward(&self.hidden, hd, rows, out);
        tanh_in_place(&mut out[..rows * d]);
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

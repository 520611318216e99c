//! SVG-LP (Denton & Fergus 2018, "Stochastic Video Generation with a Learned Prior") as the
//! study configured it (STUDY §4, its `SVG.py` and `models/dcgan_32.py`), on 32×32×3
//! tactile images. 7,745,003 parameters at the study's sizes, which options `nf` (32),
//! `g_dim` (256), `z_dim` (10) and `rnn_size` (256) change (a small SVG for tests).
//!
//! - **Encoder** (DCGAN-32, nf = 32): `c1` conv 4×4 stride 2 pad 1 3 → 32 (32 → 16), `c2`
//!   32 → 64 (→ 8), `c3` 64 → 128 (→ 4), each + batch norm + leaky ReLU 0.2; `c4` conv 4×4
//!   128 → g = 256 (→ 1) + batch norm + tanh. It returns g and the skips (h1, h2, h3).
//!   (The "32 → 64 → 128 channels" are these; Denton's own nf = 64 would give 9.6 M.)
//! - **Decoder**: `upc1` transposed 4×4 256 → 256 (1 → 4) + BN + leaky; `upc2` on
//!   concat(d1, h3) 384 → 64 (→ 8); `upc3` on concat(d2, h2) 128 → 32 (→ 16), each + BN +
//!   leaky; `upc4` on concat(d3, h1) 64 → 3 (→ 32) + sigmoid. The skips come from the
//!   encoding of the current input frame.
//! - **Frame predictor**: Linear(g + z + 2·P → 256), 4 stacked LSTM cells 256,
//!   Linear(256 → g) + tanh. **Posterior** q(z | x_{i+1}) and **prior** p(z | x_i): each
//!   Linear(g → 256), 3 LSTM cells, μ and log-variance heads of z = 10; z = μ + e^{½ logvar}·ε.
//! - **Initialisation** (Denton's `init_weights`): conv, transposed-conv and linear weights
//!   N(0, 0.02), biases 0; batch-norm γ N(1, 0.02), β 0; LSTM cells PyTorch's default.
//!   Parameter names follow the PyTorch modules (`encoder.c1.main.0.weight`,
//!   `frame_predictor.lstm.0.weight_ih`, `prior.mu_net.bias`, ...), drawn in the study's
//!   construction order (frame predictor, posterior, prior, encoder, decoder).
//!
//! **Step i** (i = 0 ..= c+h−2, predicting frame i+1): encode the input frame x_i → (g_i,
//! skips); z from the posterior on g_{i+1} (training) or the prior on g_i (evaluation);
//! ĝ = predictor(concat(g_i, z, p_0, a_i)); x̂_{i+1} = decoder(ĝ, skips).
//!
//! **Action input.** The study's code feeds [p_0, p_i] (the pose of the *input* frame; STUDY
//! writes [p_0, p_i]); every other model of the harness, through the shared rollout, gets
//! the pose of the frame being predicted, p_{i+1}. Option `action: next` (default) uses
//! [p_0, p_{i+1}], the harness's convention, so SVG knows the planned motion like the other
//! action-conditioned models; `action: current` reproduces the study's [p_0, p_i]. Training
//! and evaluation use the same choice.
//!
//! **Training** ([`Model::training_loss`]): teacher forcing, as in Denton's code: every step
//! sees the ground-truth frame x_i, the posterior the target frame x_{i+1}. Since no step
//! then depends on another's output, all c+h frames of a batch go through the encoder in
//! one call ([B·T, 3, 32, 32]) and all c+h−1 steps through the decoder in one call; only the
//! three small recurrent stacks run step by step. Batch norm therefore normalises over all
//! frames of the batch at once (the study's code normalised each step's 16 images). Loss =
//! Σ over all c+h−1 steps of L(x̂_{i+1}, x_{i+1}) (L the spec's loss, mean per step; the
//! study's is L1) + 0.1·Σ_i KL(q_i ‖ p_i), the KL summed over z and averaged over windows
//! (the study's `kl_criterion`). (The study's own loop fed its predictions back in the
//! horizon while training, yet still took z from the posterior of the true frame; we follow
//! Denton's teacher forcing.)
//!
//! **Evaluation** ([`Mode::Eval`]): the closed-loop shared [`rollout`], z from the learned
//! prior only; the posterior is never run, so no horizon frame is read. Batch norm uses
//! the running statistics; option `batch_norm_at_test: batch` reproduces the study, which
//! left SVG in training mode at test time (each step normalised with the statistics of the
//! evaluation batch; the running statistics are not changed).
//!
//! **The authors' conventions** (`conventions: authors`, so that the authors' trained SVG
//! gives their predictions): their test code (`universal_test_SVG.py`, `SVG_pass_through(...,
//! test=True)`) never calls `.eval()` (batch norm on each evaluation batch's statistics:
//! `batch_norm_at_test: batch`), feeds [p_0, p_i] (`action: current`), draws z from the
//! learned prior, and runs batches of 16 windows (SVG.py's `batch_size`), padding the last
//! one with zero windows (zero images and poses) that enter the batch statistics and are
//! cut from the predictions ([`Svg::forward_with_noise`]). Our evaluation batches hold
//! consecutive windows of one trial from its first, as their per-trial loader's, so the
//! groups are theirs when `evaluation.batch_size` is a multiple of 16 (the default 32 is).
//! Images are theirs, mirrored ([`Model::authors_images_mirrored`]). Contrary options are
//! an error.
//!
//! **Noise** is never drawn from candle's generator. In evaluation, window w's ε for sample
//! s is a ChaCha8 stream seeded by SHA-256(model seed, s, w's context frames and poses), so a
//! window gets the same noise whatever batch, thread or order it is scored in. In training,
//! the seed hashes the whole batch (its frames and poses; ChaCha stream = the window's index
//! in it): each epoch's reshuffled batches draw fresh noise, and a resumed run draws what an
//! uninterrupted one would.

use super::model::{parse_options, Conventions, Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::common::random::standard_normal;
use crate::data::image::CHANNELS;
use crate::data::{Batch, Representation};
use crate::nn::{
    rollout, BatchNorm, BatchStats, BoundLinear, BoundLstm, ConvShape, ConvTranspose2d, Init, Linear, Lstm, LstmState,
    Mode, ParamStore, RecurrentCell, StridedConv2d,
};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use sha2::{Digest, Sha256};

/// Side of SVG's tactile images.
pub const IMAGE_SIZE: usize = 32;
/// LSTM cells of the frame predictor.
const PREDICTOR_LAYERS: usize = 4;
/// LSTM cells of the posterior and of the prior.
const GAUSSIAN_LAYERS: usize = 3;
/// Weight of the KL term (the study's β).
pub const BETA: f64 = 0.1;
/// Negative slope of the leaky ReLUs.
const LEAK: f64 = 0.2;
/// Denton's initialisation of convolutions, linear layers and batch norms.
const INIT: Init = Init::Normal { std: 0.02 };
/// Windows per evaluation batch of the authors' test code (`batch_size` of SVG.py's
/// `features`), its last batch padded with zero windows.
pub const AUTHORS_BATCH: usize = 16;

/// How batch norm normalises at test time (option `batch_norm_at_test`).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum BatchNormAtTest {
    /// Running statistics (PyTorch's `eval()`), the default.
    #[default]
    Running,
    /// The evaluation batch's own statistics, as the study's code (left in `train()` mode).
    Batch,
}

/// Which pose is the action of step i (option `action`).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ActionPose {
    /// p_{i+1}, the pose at the frame being predicted (the harness's rollout convention).
    #[default]
    Next,
    /// p_i, the pose at the input frame (the study's code).
    Current,
}

/// Options of `svg`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SvgOptions {
    #[serde(default)]
    batch_norm_at_test: Option<BatchNormAtTest>,
    #[serde(default)]
    action: Option<ActionPose>,
    #[serde(default = "study_nf")]
    nf: usize,
    #[serde(default = "study_g_dim")]
    g_dim: usize,
    #[serde(default = "study_z_dim")]
    z_dim: usize,
    #[serde(default = "study_rnn_size")]
    rnn_size: usize,
}

/// The study's `nf`: base channel count of the DCGAN-32 encoder and decoder.
fn study_nf() -> usize {
    32
}

/// The study's `g_dim`: size of a frame's encoding g.
fn study_g_dim() -> usize {
    256
}

/// The study's `z_dim`: size of the latent z.
fn study_z_dim() -> usize {
    10
}

/// The study's `rnn_size`: hidden size of every LSTM cell.
fn study_rnn_size() -> usize {
    256
}

/// SVG's sizes (options `nf`, `g_dim`, `z_dim`, `rnn_size`; the study's by default).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SvgSizes {
    /// Base channel count of the encoder and decoder.
    pub nf: usize,
    /// Size of a frame's encoding g.
    pub g: usize,
    /// Size of the latent z.
    pub z: usize,
    /// Hidden size of every LSTM cell.
    pub rnn: usize,
}

// ---- Convolutional blocks -------------------------------------------------------------------

/// The activation closing a block.
#[derive(Debug, Clone, Copy)]
enum Act {
    Leaky,
    Tanh,
    Sigmoid,
}

impl Act {
    fn apply(self, x: &Tensor) -> Result<Tensor> {
        match self {
            // max(x, 0) − 0.2·max(−x, 0): leaky ReLU from ops with gradients.
            Act::Leaky if crate::ops::path::fast(x) => crate::ops::norm::leaky_relu(x, LEAK as f32),
            Act::Leaky => x.relu()? - (x.neg()?.relu()? * LEAK)?,
            Act::Tanh => x.tanh(),
            Act::Sigmoid => candle_nn::ops::sigmoid(x),
        }
    }
}

/// A strided or a transposed convolution.
enum ConvLayer {
    Down(StridedConv2d),
    Up(ConvTranspose2d),
}

/// Convolution, optional batch norm, activation: `<name>.0` (conv) and `<name>.1` (BN), as
/// the PyTorch `nn.Sequential`s name them.
struct Block {
    conv: ConvLayer,
    bn: Option<BatchNorm>,
    act: Act,
}

impl Block {
    fn new(p: &mut ParamStore, name: &str, shape: ConvShape, transposed: bool, bn: bool, act: Act) -> Result<Self> {
        let conv_name = format!("{name}.0");
        let conv = if transposed {
            ConvLayer::Up(ConvTranspose2d::new(p, &conv_name, shape, INIT)?)
        } else {
            ConvLayer::Down(StridedConv2d::new(p, &conv_name, shape, INIT)?)
        };
        let bn = if bn { Some(BatchNorm::new(p, &format!("{name}.1"), shape.out_ch, INIT)?) } else { None };
        Ok(Block { conv, bn, act })
    }

    fn forward(&self, x: &Tensor, stats: BatchStats, mode: Mode) -> Result<Tensor> {
        let y = match &self.conv {
            ConvLayer::Down(c) => c.forward(x, mode)?,
            ConvLayer::Up(c) => c.forward(x, mode)?,
        };
        let y = match &self.bn {
            Some(bn) => bn.forward(&y, stats, mode)?,
            None => y,
        };
        self.act.apply(&y)
    }
}

/// 4×4 convolution shape.
fn k4(in_ch: usize, out_ch: usize, stride: usize, padding: usize) -> ConvShape {
    ConvShape { in_ch, out_ch, k: 4, stride, padding, output_padding: 0 }
}

/// The DCGAN-32 encoder (`encoder.*`).
struct Encoder {
    c1: Block,
    c2: Block,
    c3: Block,
    c4: Block,
}

/// A frame's encoding `[N, g]` and its skips h1 `[N, nf, 16, 16]`, h2 `[N, 2·nf, 8, 8]`, h3
/// `[N, 4·nf, 4, 4]`.
struct Encoded {
    g: Tensor,
    skips: [Tensor; 3],
}

impl Encoder {
    fn new(p: &mut ParamStore, s: SvgSizes) -> Result<Self> {
        let (nf, g) = (s.nf, s.g);
        Ok(Encoder {
            c1: Block::new(p, "encoder.c1.main", k4(CHANNELS, nf, 2, 1), false, true, Act::Leaky)?,
            c2: Block::new(p, "encoder.c2.main", k4(nf, 2 * nf, 2, 1), false, true, Act::Leaky)?,
            c3: Block::new(p, "encoder.c3.main", k4(2 * nf, 4 * nf, 2, 1), false, true, Act::Leaky)?,
            c4: Block::new(p, "encoder.c4", k4(4 * nf, g, 1, 0), false, true, Act::Tanh)?,
        })
    }

    /// Encodes `[N, 3, 32, 32]` images.
    fn forward(&self, x: &Tensor, stats: BatchStats, mode: Mode) -> Result<Encoded> {
        let h1 = self.c1.forward(x, stats, mode)?;
        let h2 = self.c2.forward(&h1, stats, mode)?;
        let h3 = self.c3.forward(&h2, stats, mode)?;
        let g = self.c4.forward(&h3, stats, mode)?.flatten_from(1)?;
        Ok(Encoded { g, skips: [h1, h2, h3] })
    }
}

/// The DCGAN-32 decoder with skips (`decoder.*`).
struct Decoder {
    upc1: Block,
    upc2: Block,
    upc3: Block,
    upc4: Block,
}

impl Decoder {
    fn new(p: &mut ParamStore, s: SvgSizes) -> Result<Self> {
        let (nf, g) = (s.nf, s.g);
        Ok(Decoder {
            upc1: Block::new(p, "decoder.upc1", k4(g, 8 * nf, 1, 0), true, true, Act::Leaky)?,
            upc2: Block::new(p, "decoder.upc2.main", k4(8 * nf + 4 * nf, 2 * nf, 2, 1), true, true, Act::Leaky)?,
            upc3: Block::new(p, "decoder.upc3.main", k4(2 * nf + 2 * nf, nf, 2, 1), true, true, Act::Leaky)?,
            upc4: Block::new(p, "decoder.upc4", k4(nf + nf, CHANNELS, 2, 1), true, false, Act::Sigmoid)?,
        })
    }

    /// Decodes `g` `[N, g]` with the skips of the input frames into `[N, 3, 32, 32]`.
    fn forward(&self, g: &Tensor, skips: &[Tensor; 3], stats: BatchStats, mode: Mode) -> Result<Tensor> {
        let (n, g_dim) = g.dims2()?;
        let d1 = self.upc1.forward(&g.reshape((n, g_dim, 1, 1))?, stats, mode)?;
        let d2 = self.upc2.forward(&Tensor::cat(&[&d1, &skips[2]], 1)?, stats, mode)?;
        let d3 = self.upc3.forward(&Tensor::cat(&[&d2, &skips[1]], 1)?, stats, mode)?;
        self.upc4.forward(&Tensor::cat(&[&d3, &skips[0]], 1)?, stats, mode)
    }
}

// ---- Recurrent stacks -----------------------------------------------------------------------

/// Linear embedding followed by stacked LSTM cells (`<name>.embed`, `<name>.lstm.<k>`): the
/// trunk of Denton's `lstm` and `gaussian_lstm`.
struct LstmStack {
    embed: Linear,
    cells: Vec<Lstm>,
}

impl LstmStack {
    fn new(p: &mut ParamStore, name: &str, input: usize, rnn: usize, layers: usize) -> Result<Self> {
        let embed = Linear::with_init(p, &format!("{name}.embed"), input, rnn, INIT)?;
        let cells = (0..layers).map(|k| Lstm::cell(p, &format!("{name}.lstm.{k}"), rnn, rnn)).collect::<Result<_>>()?;
        Ok(LstmStack { embed, cells })
    }

    fn bind(&self, mode: Mode) -> Result<BoundStack> {
        Ok(BoundStack {
            embed: self.embed.bind(mode)?,
            cells: self.cells.iter().map(|c| c.bind(mode)).collect::<Result<_>>()?,
        })
    }
}

/// An [`LstmStack`] bound for one forward pass.
struct BoundStack {
    embed: BoundLinear,
    cells: Vec<BoundLstm>,
}

impl BoundStack {
    /// The zero state of every cell.
    fn zero(&self) -> Vec<LstmState> {
        self.cells.iter().map(|_| LstmState::zero()).collect()
    }

    /// One step on `x` `[B, input]`: the top cell's output `[B, rnn]` and the new states.
    fn step(&self, x: &Tensor, states: &[LstmState]) -> Result<(Tensor, Vec<LstmState>)> {
        let mut h = self.embed.forward(x)?;
        let mut next = Vec::with_capacity(self.cells.len());
        for (cell, s) in self.cells.iter().zip(states) {
            let (out, state) = cell.step(&h, s)?;
            h = out;
            next.push(state);
        }
        Ok((h, next))
    }

    /// The whole sequence `xs` `[T, B, input]` from the zero state, layer by layer (every
    /// input known in advance): the top cell's outputs `[T, B, rnn]`.
    fn sequence(&self, xs: &Tensor) -> Result<Tensor> {
        let (t, b, input) = xs.dims3()?;
        let mut h = self.embed.forward(&xs.reshape((t * b, input))?)?;
        let rnn = h.dims()[1];
        h = h.reshape((t, b, rnn))?;
        for cell in &self.cells {
            h = cell.sequence(&h)?;
        }
        Ok(h)
    }
}

/// Denton's `gaussian_lstm` (posterior or prior): a stack and the μ / log-variance heads.
struct GaussianLstm {
    stack: LstmStack,
    mu: Linear,
    logvar: Linear,
}

impl GaussianLstm {
    fn new(p: &mut ParamStore, name: &str, s: SvgSizes) -> Result<Self> {
        Ok(GaussianLstm {
            stack: LstmStack::new(p, name, s.g, s.rnn, GAUSSIAN_LAYERS)?,
            mu: Linear::with_init(p, &format!("{name}.mu_net"), s.rnn, s.z, INIT)?,
            logvar: Linear::with_init(p, &format!("{name}.logvar_net"), s.rnn, s.z, INIT)?,
        })
    }

    fn bind(&self, mode: Mode) -> Result<BoundGaussian> {
        Ok(BoundGaussian { stack: self.stack.bind(mode)?, mu: self.mu.bind(mode)?, logvar: self.logvar.bind(mode)? })
    }
}

/// A [`GaussianLstm`] bound for one forward pass.
struct BoundGaussian {
    stack: BoundStack,
    mu: BoundLinear,
    logvar: BoundLinear,
}

impl BoundGaussian {
    /// One step on an encoding `[B, g]`: (μ, log σ²) `[B, z]` and the new states.
    fn step(&self, g: &Tensor, states: &[LstmState]) -> Result<(Tensor, Tensor, Vec<LstmState>)> {
        let (h, next) = self.stack.step(g, states)?;
        Ok((self.mu.forward(&h)?, self.logvar.forward(&h)?, next))
    }

    /// The whole sequence of encodings `[T, B, g]` from the zero state: (μ, log σ²) `[T, B, z]`.
    fn sequence(&self, g: &Tensor) -> Result<(Tensor, Tensor)> {
        let (t, b, _) = g.dims3()?;
        let h = self.stack.sequence(g)?.flatten_to(1)?;
        let (mu, logvar) = (self.mu.forward(&h)?, self.logvar.forward(&h)?);
        let z = mu.dims()[1];
        Ok((mu.reshape((t, b, z))?, logvar.reshape((t, b, z))?))
    }
}

/// z = μ + e^{½ logvar}·ε.
fn reparameterise(mu: &Tensor, logvar: &Tensor, eps: &Tensor) -> Result<Tensor> {
    mu + (logvar * 0.5)?.exp()?.mul(eps)?
}

/// KL(N(μ1, σ1²) ‖ N(μ2, σ2²)) per element, as the study's `kl_criterion`:
/// log(σ2/σ1) + (σ1² + (μ1 − μ2)²) / (2σ2²) − ½.
pub fn gaussian_kl(mu1: &Tensor, logvar1: &Tensor, mu2: &Tensor, logvar2: &Tensor) -> Result<Tensor> {
    let log_ratio = ((logvar2 - logvar1)? * 0.5)?;
    let num = (logvar1.exp()? + (mu1 - mu2)?.sqr()?)?;
    let den = (logvar2.exp()? * 2.0)?;
    (log_ratio + num.div(&den)?)? - 0.5
}

// ---- The model ------------------------------------------------------------------------------

/// The SVG-LP model.
pub struct Svg {
    info: ModelInfo,
    frame_predictor: LstmStack,
    predictor_out: Linear,
    posterior: GaussianLstm,
    prior: GaussianLstm,
    encoder: Encoder,
    decoder: Decoder,
    bn_at_test: BatchNormAtTest,
    action: ActionPose,
    sizes: SvgSizes,
    conventions: Conventions,
    seed: u64,
    varmap: VarMap,
}

impl Svg {
    /// Builds the model for `cfg.pose_dim` (2·P action values), weights drawn from
    /// `cfg.seed` in the study's order: frame predictor, posterior, prior, encoder, decoder.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        let options: SvgOptions = parse_options(cfg, "svg")?;
        let (bn_at_test, action) = match cfg.conventions {
            Conventions::Harness => {
                (options.batch_norm_at_test.unwrap_or_default(), options.action.unwrap_or_default())
            }
            Conventions::Authors => {
                let bn = options.batch_norm_at_test.unwrap_or(BatchNormAtTest::Batch);
                let action = options.action.unwrap_or(ActionPose::Current);
                anyhow::ensure!(
                    bn == BatchNormAtTest::Batch,
                    "options of model svg: batch_norm_at_test: running contradicts conventions: authors (the \
                     authors' test code never calls .eval(): batch); drop the option"
                );
                anyhow::ensure!(
                    action == ActionPose::Current,
                    "options of model svg: action: next contradicts conventions: authors (their SVG feeds the \
                     pose of the input frame: current); drop the option"
                );
                (bn, action)
            }
        };
        let sizes = SvgSizes { nf: options.nf, g: options.g_dim, z: options.z_dim, rnn: options.rnn_size };
        for (key, v) in [("nf", sizes.nf), ("g_dim", sizes.g), ("z_dim", sizes.z), ("rnn_size", sizes.rnn)] {
            anyhow::ensure!(v >= 1, "options of model svg: {key}: must be >= 1, got {v}");
        }
        let mut p = cfg.param_store();
        let input = sizes.g + sizes.z + 2 * cfg.pose_dim;
        let frame_predictor = LstmStack::new(&mut p, "frame_predictor", input, sizes.rnn, PREDICTOR_LAYERS)?;
        let predictor_out = Linear::with_init(&mut p, "frame_predictor.output.0", sizes.rnn, sizes.g, INIT)?;
        let posterior = GaussianLstm::new(&mut p, "posterior", sizes)?;
        let prior = GaussianLstm::new(&mut p, "prior", sizes)?;
        let encoder = Encoder::new(&mut p, sizes)?;
        let decoder = Decoder::new(&mut p, sizes)?;
        let info = ModelInfo {
            name: "svg".into(),
            display_name: "SVG".into(),
            representation: Representation::Image { size: IMAGE_SIZE },
            features: Features {
                action_conditioned: true,
                stochastic: true,
                image: true,
                encoder_decoder: true,
                ..Features::default()
            },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 100, learning_rate: 1e-4, batch_size: 16 },
            residual: false,
        };
        Ok(Svg {
            info,
            frame_predictor,
            predictor_out,
            posterior,
            prior,
            encoder,
            decoder,
            bn_at_test,
            action,
            sizes,
            conventions: cfg.conventions,
            seed: cfg.seed,
            varmap: p.into_varmap(),
        })
    }

    /// How batch norm normalises in a forward pass of `mode`.
    fn stats(&self, mode: Mode) -> BatchStats {
        match (mode, self.bn_at_test) {
            (Mode::Train, _) => BatchStats::Batch,
            (Mode::Eval, BatchNormAtTest::Running) => BatchStats::Running,
            (Mode::Eval, BatchNormAtTest::Batch) => BatchStats::BatchFrozen,
        }
    }

    /// Teacher-forced pass over every step of `batch`: the predictions of frames 1 ..= c+h−1
    /// `[B, c+h−1, 3, S, S]` and Σ_i KL(q_i ‖ p_i) summed over windows and z (a scalar).
    pub fn teacher_forced(&self, batch: &Batch) -> Result<(Tensor, Tensor)> {
        let dims = batch.frames.dims().to_vec();
        let (b, t) = (dims[0], batch.context + batch.horizon);
        if dims.len() != 5 || dims[1] < t || t < 2 {
            candle_core::bail!("svg: expected [B, c+h ≥ 2, 3, S, S] frames, got {dims:?}");
        }
        let steps = t - 1;
        let mode = Mode::Train;
        let stats = BatchStats::Batch;
        let frames = batch.frames.narrow(1, 0, t)?;
        let image = &dims[2..];
        let enc = self.encoder.forward(&frames.reshape([&[b * t], image].concat())?, stats, mode)?;
        let (g_dim, rnn) = (self.sizes.g, self.sizes.rnn);
        // Teacher forcing: every input of the three recurrent stacks is known before the
        // recurrence, so each runs layer by layer over all steps ([`BoundStack::sequence`]).
        let g = enc.g.reshape((b, t, g_dim))?.transpose(0, 1)?.contiguous()?; // [T, B, g]
        let (g_in, g_next) = (g.narrow(0, 0, steps)?, g.narrow(0, 1, steps)?);
        let poses = batch.poses.narrow(1, 0, t)?.transpose(0, 1)?.contiguous()?; // [T, B, P]
        let state_pose = poses.get(0)?.unsqueeze(0)?.broadcast_as((steps, b, poses.dims()[2]))?;
        let actions = poses.narrow(0, self.action_index(0), steps)?;
        let eps = self.train_noise(batch, steps)?; // [steps, B, z]
        let (fp, posterior, prior) =
            (self.frame_predictor.bind(mode)?, self.posterior.bind(mode)?, self.prior.bind(mode)?);
        let out = self.predictor_out.bind(mode)?;
        let (mu, logvar) = posterior.sequence(&g_next)?;
        let (mu_p, logvar_p) = prior.sequence(&g_in)?;
        let z = reparameterise(&mu, &logvar, &eps)?;
        let h = fp.sequence(&Tensor::cat(&[&g_in, &z, &state_pose.contiguous()?, &actions], 2)?)?;
        // [steps, B, g] → window-major [B·steps, g], like the skips below.
        let g_pred = out
            .forward(&h.reshape((steps * b, rnn))?)?
            .tanh()?
            .reshape((steps, b, g_dim))?
            .transpose(0, 1)?
            .contiguous()?;
        let kl = gaussian_kl(&mu, &logvar, &mu_p, &logvar_p)?.sum_all()?;
        // The skips of input frames 0 ..= c+h−2, window-major like the stacked predictions.
        let skips = enc.skips.each_ref().map(|s| {
            let d = s.dims();
            s.reshape((b, t, d[1], d[2], d[3]))?.narrow(1, 0, steps)?.reshape((b * steps, d[1], d[2], d[3]))
        });
        let [s1, s2, s3] = skips;
        let pred = self.decoder.forward(&g_pred.reshape((b * steps, g_dim))?, &[s1?, s2?, s3?], stats, mode)?;
        Ok((pred.reshape([&[b, steps], image].concat())?, kl))
    }

    /// Index of the pose used as the action of step `i`.
    fn action_index(&self, i: usize) -> usize {
        match self.action {
            ActionPose::Next => i + 1,
            ActionPose::Current => i,
        }
    }

    /// Training noise `[steps, B, z]`: a ChaCha8 generator seeded by SHA-256 of the model seed
    /// and the whole batch (frames and poses), stream b for window b.
    fn train_noise(&self, batch: &Batch, steps: usize) -> Result<Tensor> {
        let mut hash = Sha256::new();
        hash.update(b"svg-train");
        hash.update(self.seed.to_le_bytes());
        hash_values(&mut hash, &batch.frames)?;
        hash_values(&mut hash, &batch.poses)?;
        let seed: [u8; 32] = hash.finalize().into();
        let per_window = (0..batch.len())
            .map(|w| {
                let mut rng = ChaCha8Rng::from_seed(seed);
                rng.set_stream(w as u64);
                normals(&mut rng, steps * self.sizes.z)
            })
            .collect();
        noise_tensor(per_window, steps, self.sizes.z, batch)
    }

    /// Evaluation noise `[steps, B, z]` of `sample`: window w's generator is seeded by SHA-256
    /// of the model seed, the sample index and w's context frames and context poses (never its
    /// horizon frames), so it does not depend on the batch it is in.
    pub fn eval_noise(&self, batch: &Batch, steps: usize, sample: u64) -> Result<Tensor> {
        let context = batch.context_frames()?;
        let context_poses = batch.poses.narrow(1, 0, batch.context)?;
        let per_window = (0..batch.len())
            .map(|w| {
                let mut hash = Sha256::new();
                hash.update(b"svg-eval");
                hash.update(self.seed.to_le_bytes());
                hash.update(sample.to_le_bytes());
                hash_values(&mut hash, &context.get(w)?)?;
                hash_values(&mut hash, &context_poses.get(w)?)?;
                let seed: [u8; 32] = hash.finalize().into();
                Ok(normals(&mut ChaCha8Rng::from_seed(seed), steps * self.sizes.z))
            })
            .collect::<Result<_>>()?;
        noise_tensor(per_window, steps, self.sizes.z, batch)
    }

    /// The closed-loop rollout of `batch` in `mode` with z from the learned prior and the
    /// noise `eps` `[c+h−1, B', z]` (ε of step i and window w at `[i, w]`), for comparing
    /// with another implementation at a fixed noise draw. Under the authors' conventions an
    /// evaluation runs, as their test code, in groups of [`AUTHORS_BATCH`] windows in order,
    /// the last group padded with zero windows (zero frames and poses, which enter its batch
    /// statistics and are cut from the predictions): B' is then B rounded up to a multiple
    /// of [`AUTHORS_BATCH`], the padding windows' noise after the windows'. Else B' = B.
    pub fn forward_with_noise(&self, batch: &Batch, mode: Mode, eps: &Tensor) -> Result<Tensor> {
        let padded = self.padded(batch, mode)?;
        let (b, groups) = (padded.len(), self.group(mode).unwrap_or(padded.len().max(1)));
        if eps.dims().get(1) != Some(&b) {
            candle_core::bail!("svg: noise for {b} windows expected, got {:?}", eps.dims());
        }
        let outs = (0..b.div_ceil(groups))
            .map(|k| {
                let n = groups.min(b - k * groups);
                let part = Batch {
                    frames: padded.frames.narrow(0, k * groups, n)?,
                    poses: padded.poses.narrow(0, k * groups, n)?,
                    ..padded.clone()
                };
                self.rollout_with(&part, mode, &eps.narrow(1, k * groups, n)?)
            })
            .collect::<Result<Vec<_>>>()?;
        match outs.len() {
            0 => self.rollout_with(batch, mode, eps),
            _ => Tensor::cat(&outs, 0)?.narrow(0, 0, batch.len()),
        }
    }

    /// Windows per evaluation group: [`AUTHORS_BATCH`] under the authors' conventions in
    /// evaluation, else none (the batch as given).
    fn group(&self, mode: Mode) -> Option<usize> {
        (self.conventions == Conventions::Authors && mode == Mode::Eval).then_some(AUTHORS_BATCH)
    }

    /// `batch` padded with zero windows to a multiple of [`Svg::group`] (as it is otherwise).
    fn padded(&self, batch: &Batch, mode: Mode) -> Result<Batch> {
        let Some(group) = self.group(mode) else { return Ok(batch.clone()) };
        let pad = batch.len().div_ceil(group) * group - batch.len();
        if pad == 0 {
            return Ok(batch.clone());
        }
        let zeros = |t: &Tensor| {
            let mut dims = t.dims().to_vec();
            dims[0] = pad;
            Tensor::cat(&[t, &Tensor::zeros(dims, t.dtype(), t.device())?], 0)
        };
        Ok(Batch { frames: zeros(&batch.frames)?, poses: zeros(&batch.poses)?, ..batch.clone() })
    }

    /// The closed-loop rollout of `batch` with the noise `eps` `[c+h−1, B, z]`.
    fn rollout_with(&self, batch: &Batch, mode: Mode, eps: &Tensor) -> Result<Tensor> {
        rollout(&self.cell(mode, eps)?, batch)
    }

    /// The layers bound for one closed-loop rollout in `mode` with the noise `eps`.
    fn cell(&self, mode: Mode, eps: &Tensor) -> Result<SvgCell<'_>> {
        Ok(SvgCell {
            model: self,
            fp: self.frame_predictor.bind(mode)?,
            out: self.predictor_out.bind(mode)?,
            prior: self.prior.bind(mode)?,
            eps: eps.clone(),
            stats: self.stats(mode),
            mode,
        })
    }
}

/// Feeds the f32 values of `t` (little-endian bytes) to `hash`.
fn hash_values(hash: &mut Sha256, t: &Tensor) -> Result<()> {
    for v in t.flatten_all()?.to_vec1::<f32>()? {
        hash.update(v.to_le_bytes());
    }
    Ok(())
}

/// `n` standard normal draws as f32.
fn normals(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| standard_normal(rng) as f32).collect()
}

/// Per-window draws (`steps · z` each, step-major) as a time-major `[steps, B, z]` tensor.
fn noise_tensor(per_window: Vec<Vec<f32>>, steps: usize, z: usize, batch: &Batch) -> Result<Tensor> {
    let b = per_window.len();
    let flat: Vec<f32> = per_window.into_iter().flatten().collect();
    Tensor::from_vec(flat, (b, steps, z), batch.frames.device())?.transpose(0, 1)?.contiguous()
}

/// SVG's layers bound for one closed-loop rollout.
struct SvgCell<'a> {
    model: &'a Svg,
    fp: BoundStack,
    out: BoundLinear,
    prior: BoundGaussian,
    eps: Tensor,
    stats: BatchStats,
    mode: Mode,
}

/// The recurrent state of a rollout: predictor and prior cells, the step index (which ε),
/// and the pose of the current input frame (for `action: current`; `None` at step 0, p_0).
struct SvgState {
    fp: Vec<LstmState>,
    prior: Vec<LstmState>,
    step: usize,
    pose: Option<Tensor>,
}

impl RecurrentCell for SvgCell<'_> {
    type State = SvgState;

    fn zero_state(&self, _batch: usize) -> Result<SvgState> {
        Ok(SvgState { fp: self.fp.zero(), prior: self.prior.stack.zero(), step: 0, pose: None })
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: SvgState) -> Result<(Tensor, SvgState)> {
        let (enc, h, next) = self.recur(x, action, state_pose, s)?;
        let y = self.model.decoder.forward(&self.out.forward(&h)?.tanh()?, &enc.skips, self.stats, self.mode)?;
        Ok((y, next))
    }

    /// The encoder and the recurrent stacks; the decoder only in [`RecurrentCell::step`],
    /// unless its batch norms update their running statistics (a rollout in training mode),
    /// which every step's decoder call moves.
    fn advance(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: SvgState) -> Result<SvgState> {
        if matches!(self.stats, BatchStats::Batch) {
            return Ok(self.step(x, action, state_pose, s)?.1);
        }
        Ok(self.recur(x, action, state_pose, s)?.2)
    }
}

impl SvgCell<'_> {
    /// The encoding of `x`, the frame predictor's output h and the new state.
    fn recur(
        &self,
        x: &Tensor,
        action: &Tensor,
        state_pose: &Tensor,
        s: SvgState,
    ) -> Result<(Encoded, Tensor, SvgState)> {
        let enc = self.model.encoder.forward(x, self.stats, self.mode)?;
        let (mu_p, logvar_p, prior) = self.prior.step(&enc.g, &s.prior)?;
        let z = reparameterise(&mu_p, &logvar_p, &self.eps.get(s.step)?)?;
        let a = match self.model.action {
            ActionPose::Next => action,
            ActionPose::Current => s.pose.as_ref().unwrap_or(state_pose),
        };
        let (h, fp) = self.fp.step(&Tensor::cat(&[&enc.g, &z, state_pose, a], 1)?, &s.fp)?;
        Ok((enc, h, SvgState { fp, prior, step: s.step + 1, pose: Some(action.clone()) }))
    }
}

impl Model for Svg {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        self.forward_sample(batch, mode, 0)
    }

    /// The closed-loop rollout with z from the learned prior, noise of `sample`
    /// ([`Svg::forward_with_noise`]; the padding windows of the authors' conventions draw
    /// theirs as the windows do).
    fn forward_sample(&self, batch: &Batch, mode: Mode, sample: u64) -> Result<Tensor> {
        let steps = batch.context + batch.horizon - 1;
        let eps = self.eval_noise(&self.padded(batch, mode)?, steps, sample)?;
        self.forward_with_noise(batch, mode, &eps)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }

    fn authors_images_mirrored(&self) -> bool {
        true
    }

    /// Σ over all c+h−1 teacher-forced steps of `kind` (mean per step) + 0.1·KL, the KL
    /// summed over steps and z and averaged over windows.
    fn training_loss(&self, batch: &Batch, kind: LossKind) -> Result<Tensor> {
        if kind == LossKind::WeightedL1 {
            candle_core::bail!(
                "svg: loss weighted_l1 is not defined for SVG's every-step objective; use l1 (the study's) or mse"
            );
        }
        let (pred, kl) = self.teacher_forced(batch)?;
        let t = batch.context + batch.horizon;
        let target = batch.frames.narrow(1, 1, t - 1)?;
        let recon = (crate::nn::loss::horizon_loss(kind, &pred, &target)? * (t - 1) as f64)?;
        recon + (kl * (BETA / batch.len() as f64))?
    }
}

#[cfg(test)]
mod tests {
    use super::Svg;
    use crate::models::model::{Conventions, ModelConfig};
    use crate::nn::rollout::checks::{assert_advance_is_step, batch};
    use crate::nn::Mode;

    #[test]
    fn context_steps_without_the_decoder_change_nothing() {
        for conventions in [Conventions::Harness, Conventions::Authors] {
            let mut options = serde_yaml_ng::Mapping::new();
            for (key, value) in [("nf", 4), ("g_dim", 8), ("z_dim", 2), ("rnn_size", 8)] {
                options.insert(key.into(), value.into());
            }
            let model = Svg::new(&ModelConfig { conventions, options, ..ModelConfig::study() }).unwrap();
            let batch = batch(2, &[3, 32, 32], 6, 4);
            let eps = model.eval_noise(&batch, 4, 0).unwrap();
            // Evaluation: the decoder's batch norms use this batch's statistics without
            // updating the running ones, so the context steps skip the decoder.
            assert_advance_is_step(&model.cell(Mode::Eval, &eps).unwrap(), &batch, None);
        }
    }
}

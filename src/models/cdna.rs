//! CDNA (Finn, Goodfellow & Levine 2016, "Unsupervised learning for physical interaction
//! through video prediction"), as the study configured it (STUDY §4), on 64×64×3 tactile
//! images. Layer by layer it follows Finn's `prediction_model.py` (tensorflow/models,
//! research/video_prediction), one step per input frame:
//!
//! | layer | Finn's scope | output (64×64 input) |
//! |---|---|---|
//! | conv 5×5 stride 2 → 32, layer norm, ReLU | `scale1_conv1`, `layer_norm1` | enc0 32×32×32 |
//! | ConvLSTM 5×5 32 + layer norm | `state1`, `layer_norm2` | 32×32×32 |
//! | ConvLSTM 5×5 32 + layer norm | `state2`, `layer_norm3` | 32×32×32 |
//! | conv 3×3 stride 2 → 32, ReLU | `conv2` | enc1 16×16×32 |
//! | ConvLSTM 5×5 64 + layer norm (×2) | `state3`/`state4`, `layer_norm4`/`5` | 16×16×64 |
//! | conv 3×3 stride 2 → 64, ReLU | `conv3` | enc2 8×8×64 |
//! | [action, state] (12 values) smeared as 8×8 planes, conv 1×1 → 64, ReLU | `conv4` | enc3 8×8×64 |
//! | ConvLSTM 5×5 128 + layer norm | `state5`, `layer_norm6` | hidden5 8×8×128 |
//! | transposed conv 3×3 stride 2 → 128, ReLU | `convt1` | enc4 16×16×128 |
//! | ConvLSTM 5×5 64 + layer norm, concat enc1 | `state6`, `layer_norm7` | 16×16×96 |
//! | transposed conv 3×3 stride 2 → 96, ReLU | `convt2` | enc5 32×32×96 |
//! | ConvLSTM 5×5 32 + layer norm, concat enc0 | `state7`, `layer_norm8` | 32×32×64 |
//! | transposed conv 3×3 stride 2 → 64, layer norm, ReLU | `convt3`, `layer_norm9` | enc6 64×64×64 |
//! | 1×1 → 3, ReLU, sigmoid: the generated image | `convt4` | 64×64×3 |
//! | Linear(flattened hidden5 8192 → 10·k·k): 10 CDNA kernels k×k | `cdna_params` | |
//! | 1×1 → 11, ReLU, softmax over channels: the masks | `convt7` | 64×64×11 |
//! | Linear(12 → 6): the next state | `state_pred` | |
//!
//! The ReLUs after `convt4` and `convt7` (so the generated image is σ of a non-negative value)
//! are slim's default activation, which Finn's code does not switch off; we keep them. The
//! kernels are `relu(x − 1e-12) + 1e-12`, normalised to sum 1 each, and applied depthwise to
//! the previous image (each window its own kernels, the same kernel on every colour channel:
//! [`apply_kernels`]). The output is `mask₀·previous + mask₁·generated + Σ maskₙ₊₁·transformedₙ`;
//! on the CPU the masks' softmax and this sum are one operation with its own gradient
//! ([`crate::ops::composite`]), and the layer norms one each ([`crate::ops::norm::layer_norm`]).
//! Finn's code zips 11 masks with the 11 layers [generated, 10 transformed] after the previous
//! image, so its 10th transformed image is dropped; option `compositing: finn` (default)
//! reproduces that (the 10th kernel is predicted but never used), `compositing: all` uses
//! one more mask so that every transformed image is composited.
//!
//! The state fed to the network starts at the window's first pose p_0 and is always the
//! model's own prediction afterwards: s_{i+1} = state_pred([p_{i+1}, s_i]) (Finn's
//! `current_state = fc(state_action)`); it depends on the poses only, so the whole chain is
//! computed before the image rollout. The action at step i is p_{i+1}, as for every recurrent
//! model here, and the image rollout is the shared [`rollout`] (closed loop in evaluation).
//!
//! **ConvLSTM.** Finn's cell is TensorFlow's basic conv LSTM: one 5×5 convolution over
//! concat(input, h) to gates i, j, f, o, c' = c·σ(f + 1) + σ(i)·tanh(j), h' = tanh(c')·σ(o).
//! Ours ([`ConvLstmCell`]) splits the same convolution's outputs as i, f, o, g (g = Finn's j): a
//! permutation of output channels, the same function. The constant forget bias +1 is an
//! initialisation offset of the f slice of the bias ([`ConvLstmCell::with_forget_bias`]), which
//! with a trainable bias gives the same function and the same Adam updates.
//!
//! **Padding.** TensorFlow's "SAME" padding is asymmetric for the strided layers (5×5 stride
//! 2 on 64: one row above, two below; 3×3 stride 2: none above, one below), and a "SAME"
//! transposed 3×3 stride-2 convolution is the unpadded one (2H + 1) with its last row and
//! column dropped; both are reproduced exactly.
//!
//! **Initialisation** is PyTorch's default (uniform ±1/√fan_in, layer norm γ = 1, β = 0), not
//! slim's Xavier; the layer norm is TensorFlow's (over C, H, W per image, γ and β per channel,
//! ε = 1e-12).
//!
//! **Parameters: 7,001,334** with the default 3×3 kernels (7,001,399 with `compositing: all`;
//! 8,312,214 with Finn's 5×5). We count every weight and bias above: the seven ConvLSTM
//! convolutions (5,940,864), the three strided and one 1×1 convolutions with biases (53,536,
//! enc0 included), the three transposed convolutions with biases (267,552), the two 1×1 output
//! layers (910), the nine layer norms (γ and β per channel: 1,024), `cdna_params` (737,370) and
//! `state_pred` (78). Finn's slim layers drop the bias of the two convolutions followed by a
//! layer norm (96 fewer: 7,001,238). The study's "≈ 7.9 M" is its authors' Chainer class
//! (7,901,430), whose layer norms have γ and β per element rather than per channel (900,192
//! more; see the authors' layout below); by default we follow Finn's per-channel layer norm.
//!
//! **The authors' layout** ([`Conventions::Authors`], the spec's `conventions: authors`). The
//! study trained CDNA with its own Chainer port of Finn's model (code/CDNA/TP/TRAIN_CDNA.py:
//! `Model`, `StatelessCDNA`, `BasicConvLSTMCell`, `LayerNormalizationConv2D`, saved by
//! `serializers.save_npz`; TEST_CDNA.py predicts in Chainer's test mode, so without scheduled
//! sampling). Built with the authors' conventions, this model is that class, so that their
//! npz loads through `checkpoint:` name for name and predicts as their code:
//!
//! - names: their attribute paths (`enc0`..`enc6`, `lstm1`..`lstm7` with `.conv`,
//!   `norm_enc0.norm`, `hidden1.norm`..`hidden7.norm`, `norm_enc6.norm`, `masks`,
//!   `current_state`, `model.enc7`, `model.cdna_kerns`) with Chainer's `W`, `b`, `gamma`,
//!   `beta`;
//! - ConvLSTM gates j, i, f, o in the convolution's outputs and the forget bias +1 added in
//!   the forward pass ([`GateOrder::Jifo`], [`ConvLstmCell::with_gates`]), not in the bias;
//! - layer norms `L.LayerNormalization()` of the image flattened to `[B, C·H·W]`: γ and β
//!   per element, ε = 1e-6 ([`LayerNorm::per_element`]);
//! - symmetric padding: 5×5 stride 2 pad 2, 3×3 stride 2 pad 1, and deconvolutions 3×3
//!   stride 2 pad 1 to `outsize` 2H (PyTorch's padding 1, output padding 1): their outputs
//!   are shifted by a pixel against TensorFlow's "SAME";
//! - the two 1×1 output layers (`model.enc7`, the generated image; `masks`) are
//!   `Deconvolution2D`, weight `[in, out, 1, 1]` ([`Conv2d::transposed_1x1`]);
//! - enc3 reads concat(enc2, smeared [action, state]), the image first (and the smear
//!   carries gradients to the state chain, as in Chainer);
//! - the masks: `F.reshape(masks, (-1, 11))` and a softmax over its rows on the NCHW array,
//!   i.e. over runs of 11 consecutive values in memory order, not over the channels at a
//!   pixel ([`authors_masks`]); so the masks at a pixel need not sum to 1 and predictions
//!   leave [0, 1]. The compositing is Finn's (`compositing: all` is refused);
//! - frames: their image formatter (code/data_formatting/gen_image_dataset_2.py,
//!   `create_image`) builds the same 4×4 grid and bicubic resize as ours, then rotates it,
//!   `np.rot90(image, k=1, axes=(0, 1))`, and TRAIN_CDNA's loader only moves the channel
//!   axis (`np.rollaxis(img, 3, 1)`): their frame at row i, column j is ours at row j, column
//!   S − 1 − i. The model is given frames in our orientation, rotates them into theirs
//!   ([`to_authors_frame`]) and returns its predictions rotated back ([`from_authors_frame`]).
//!
//! The rest is the same function as the harness's layout and the same code: the state chain,
//! kernels and their normalisation, the depthwise transformation (Chainer's
//! `depthwise_convolution_2d` with the batch as channels is [`apply_kernels`]), σ(relu(·)) of
//! the generated image, and closed-loop prediction after the context. Their class fixes the
//! layer sizes for 64×64 images (`outsize`); here any `image_size` works, as in the harness's
//! layout. Training uses the harness's trainer (not Chainer's Adam and `np.random` scheduled
//! sampling); the initialisation is the harness's. Checked against Chainer 6.7.0 running the
//! authors' class (`tests/fixtures/authors/make_cdna_fixture.py`, test
//! `the_authors_cdna_saved_by_chainer_loads_and_predicts_as_chainer` in
//! `tests/authors_checkpoints.rs`).
//!
//! **Training** (STUDY §5): MSE over the h predicted frames + 1e-4 · MSE of the predicted
//! states s_{c} .. s_{c+h-1} against the true poses (Finn's loss), batch 8, lr 1e-3, and
//! scheduled sampling with k = 900: at training step t (Adam steps so far, from
//! [`Model::set_training_step`]) round(B · k/(k + exp(t/k))) windows of the batch, drawn anew
//! at every horizon input step, see their ground-truth frame instead of their own prediction.
//! The draws come from a ChaCha8 generator seeded by the model seed, on stream t. "By
//! iterations" (STUDY): Finn trained 100,000 iterations; our default of 5 epochs is about
//! 22,000 iterations of batch 8 on the study's 35,800 train windows, which takes the schedule
//! past p = 0.5 (t ≈ 6,100) and p < 1 % (t ≈ 10,300) and then trains closed-loop.

use super::model::{
    parse_options, AuthorsFormat, Conventions, Features, Model, ModelConfig, ModelInfo, TrainingDefaults,
};
use crate::data::image::{mirror_width, CHANNELS};
use crate::data::{Batch, Representation};
use crate::nn::{
    apply_kernels, rollout, rollout_scheduled, BoundConv2d, BoundConvLstmCell, BoundLinear, Channels, Conv2d,
    ConvLstmCell, ConvLstmState, ConvShape, ConvTranspose2d, GateOrder, Init, LayerNorm, Linear, Mode, ParamStore,
    RecurrentCell, StridedConv2d,
};
use crate::ops::composite::composite;
use crate::spec::LossKind;
use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarMap;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use std::sync::atomic::{AtomicU64, Ordering};

/// Channels of the seven ConvLSTMs (Finn's `lstm_size`).
const LSTM_SIZE: [usize; 7] = [32, 32, 64, 64, 128, 64, 32];
/// Kernel side of the ConvLSTMs (TensorFlow's `basic_conv_lstm_cell` default).
const LSTM_KERNEL: usize = 5;
/// TensorFlow's `layer_norm` ε.
const LN_EPS: f64 = 1e-12;
/// Chainer's `LayerNormalization` ε (the authors' layer norms).
const CHAINER_LN_EPS: f64 = 1e-6;
/// Lower bound of the kernel values before normalisation (Finn's `RELU_SHIFT`).
const RELU_SHIFT: f64 = 1e-12;
/// Weight of the state MSE in the training loss.
pub const STATE_LOSS_WEIGHT: f64 = 1e-4;

/// How the masks composite the candidate images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Compositing {
    /// N + 1 masks over [previous, generated, the first N − 1 transformed images], as Finn's
    /// code (its `zip` drops the last transformed image).
    #[default]
    Finn,
    /// N + 2 masks over [previous, generated, all N transformed images].
    All,
}

/// Options of `cdna`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CdnaOptions {
    /// Side of the CDNA kernels (the study: 3; Finn: 5).
    #[serde(default = "default_kernel_size")]
    kernel_size: usize,
    /// Number of CDNA kernels (Finn's `num_masks`).
    #[serde(default = "default_kernels")]
    kernels: usize,
    /// Side of the tactile images (a multiple of 8; the study: 64).
    #[serde(default = "default_image_size")]
    image_size: usize,
    /// Scheduled-sampling constant k (Finn's `schedsamp_k`); 0 trains closed-loop throughout.
    #[serde(default = "default_schedsamp_k")]
    schedsamp_k: f64,
    /// Which candidates the masks composite.
    #[serde(default)]
    compositing: Compositing,
}

fn default_kernel_size() -> usize {
    3
}
fn default_kernels() -> usize {
    10
}
fn default_image_size() -> usize {
    64
}
fn default_schedsamp_k() -> f64 {
    900.0
}

/// Finn's scheduled-sampling probability of feeding ground truth at training step `step`:
/// k / (k + exp(step / k)); 0 when k ≤ 0 (no scheduled sampling).
pub fn ground_truth_probability(k: f64, step: u64) -> f64 {
    if k <= 0.0 {
        return 0.0;
    }
    let e = (step as f64 / k).exp();
    if e.is_finite() {
        k / (k + e)
    } else {
        0.0
    }
}

/// The names of CDNA's layers in one layout: Finn's TensorFlow scopes (the harness's) or the
/// attribute paths of the authors' Chainer class.
struct LayerNames {
    enc0: &'static str,
    lstms: [&'static str; 7],
    /// The norms of enc0, the seven ConvLSTM outputs and enc6.
    norms: [&'static str; 9],
    conv2: &'static str,
    conv3: &'static str,
    conv4: &'static str,
    convt: [&'static str; 3],
    convt4: &'static str,
    convt7: &'static str,
    cdna_params: &'static str,
    state_pred: &'static str,
}

/// Finn's scopes.
const FINN_NAMES: LayerNames = LayerNames {
    enc0: "scale1_conv1",
    lstms: ["state1", "state2", "state3", "state4", "state5", "state6", "state7"],
    norms: [
        "layer_norm1",
        "layer_norm2",
        "layer_norm3",
        "layer_norm4",
        "layer_norm5",
        "layer_norm6",
        "layer_norm7",
        "layer_norm8",
        "layer_norm9",
    ],
    conv2: "conv2",
    conv3: "conv3",
    conv4: "conv4",
    convt: ["convt1", "convt2", "convt3"],
    convt4: "convt4",
    convt7: "convt7",
    cdna_params: "cdna_params",
    state_pred: "state_pred",
};

/// The authors' Chainer attributes (TRAIN_CDNA.py's `Model`, its `model` a `StatelessCDNA`).
const CHAINER_NAMES: LayerNames = LayerNames {
    enc0: "enc0",
    lstms: ["lstm1", "lstm2", "lstm3", "lstm4", "lstm5", "lstm6", "lstm7"],
    norms: [
        "norm_enc0.norm",
        "hidden1.norm",
        "hidden2.norm",
        "hidden3.norm",
        "hidden4.norm",
        "hidden5.norm",
        "hidden6.norm",
        "hidden7.norm",
        "norm_enc6.norm",
    ],
    conv2: "enc1",
    conv3: "enc2",
    conv4: "enc3",
    convt: ["enc4", "enc5", "enc6"],
    convt4: "model.enc7",
    convt7: "masks",
    cdna_params: "model.cdna_kerns",
    state_pred: "current_state",
};

/// The CDNA model. In the harness's layout its parameter names follow Finn's scopes:
/// `scale1_conv1.*`, `layer_norm1.*` .. `layer_norm9.*`, `state1.conv.*` .. `state7.conv.*`,
/// `conv2.*` .. `conv4.*`, `convt1.*` .. `convt4.*`, `convt7.*`, `cdna_params.*`,
/// `state_pred.*`; in the authors' ([`Conventions::Authors`]) they are the paths of their
/// Chainer class as `save_npz` writes them, `/` read as `.`: `enc0.W`, `enc0.b`,
/// `lstm1.conv.W`, `hidden1.norm.gamma`, `norm_enc6.norm.beta`, `model.enc7.W`,
/// `model.cdna_kerns.W`, `masks.W`, `current_state.W`, ...
pub struct Cdna {
    info: ModelInfo,
    enc0: StridedConv2d,
    lstms: Vec<ConvLstmCell>,
    norms: Vec<LayerNorm>,
    conv2: StridedConv2d,
    conv3: StridedConv2d,
    conv4: Conv2d,
    convt1: ConvTranspose2d,
    convt2: ConvTranspose2d,
    convt3: ConvTranspose2d,
    convt4: Conv2d,
    convt7: Conv2d,
    cdna_params: Linear,
    state_pred: Linear,
    kernel_size: usize,
    kernels: usize,
    compositing: Compositing,
    schedsamp_k: f64,
    conventions: Conventions,
    seed: u64,
    step: AtomicU64,
    varmap: VarMap,
}

/// A strided / transposed convolution shape.
fn shape(in_ch: usize, out_ch: usize, k: usize, stride: usize) -> ConvShape {
    ConvShape { in_ch, out_ch, k, stride, padding: 0, output_padding: 0 }
}

/// Renames `<name>.weight` and `<name>.bias` to Chainer's `<name>.<w>` and `<name>.<b>`
/// (`W`, `b` for convolutions and linear layers; `gamma`, `beta` for layer norms).
fn chainer_names(p: &mut ParamStore, name: &str, [w, b]: [&str; 2]) -> Result<()> {
    p.rename(&format!("{name}.weight"), &format!("{name}.{w}"))?;
    p.rename(&format!("{name}.bias"), &format!("{name}.{b}"))
}

impl Cdna {
    /// Builds the model for `cfg.pose_dim` (state and action of P values each), weights drawn
    /// from `cfg.seed` in the order of Finn's graph, in the layout of `cfg.conventions`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        let o: CdnaOptions = parse_options(cfg, "cdna")?;
        anyhow::ensure!(
            o.image_size >= 8 && o.image_size.is_multiple_of(8),
            "options of model cdna: image_size must be a positive multiple of 8, got {}",
            o.image_size
        );
        anyhow::ensure!(
            o.kernel_size % 2 == 1,
            "options of model cdna: kernel_size must be odd, got {}",
            o.kernel_size
        );
        anyhow::ensure!(o.kernels >= 1, "options of model cdna: kernels must be at least 1");
        anyhow::ensure!(
            o.schedsamp_k.is_finite() && o.schedsamp_k >= 0.0,
            "options of model cdna: schedsamp_k must be >= 0"
        );
        let authors = cfg.conventions == Conventions::Authors;
        anyhow::ensure!(
            !(authors && o.compositing == Compositing::All),
            "options of model cdna: compositing: all is not the authors' code's (their masks composite as Finn's)"
        );
        let names = if authors { &CHAINER_NAMES } else { &FINN_NAMES };
        let sa = 2 * cfg.pose_dim;
        let l = LSTM_SIZE;
        let s = o.image_size;
        let mut p = cfg.param_store();
        let pt = Init::PyTorch;
        // The authors' strided layers pad symmetrically and their transposed ones give 2H
        // exactly; the harness pads as TensorFlow's "SAME" in the forward pass.
        let (pad, out_pad) = if authors { (1, 1) } else { (0, 0) };
        let down =
            |in_ch, out_ch, k| ConvShape { padding: if authors { k / 2 } else { 0 }, ..shape(in_ch, out_ch, k, 2) };
        let up = |ch| ConvShape { padding: pad, output_padding: out_pad, ..shape(ch, ch, 3, 2) };
        let mut lstms = Vec::new();
        let mut norms = Vec::new();
        let mut lstm = |p: &mut ParamStore, i: usize, input: usize| -> Result<()> {
            lstms.push(if authors {
                ConvLstmCell::with_gates(p, names.lstms[i], input, l[i], LSTM_KERNEL, GateOrder::Jifo, 1.0)?
            } else {
                ConvLstmCell::with_forget_bias(p, names.lstms[i], input, l[i], LSTM_KERNEL, 1.0)?
            });
            Ok(())
        };
        // Norm `i` over `ch` channels of side `side`.
        let mut norm = |p: &mut ParamStore, i: usize, ch: usize, side: usize| -> Result<()> {
            norms.push(if authors {
                LayerNorm::per_element(p, names.norms[i], &[ch, side, side], CHAINER_LN_EPS)?
            } else {
                LayerNorm::new(p, names.norms[i], ch, LN_EPS)?
            });
            Ok(())
        };
        let enc0 = StridedConv2d::new(&mut p, names.enc0, down(CHANNELS, 32, 5), pt)?;
        norm(&mut p, 0, 32, s / 2)?;
        lstm(&mut p, 0, 32)?;
        norm(&mut p, 1, l[0], s / 2)?;
        lstm(&mut p, 1, l[0])?;
        norm(&mut p, 2, l[1], s / 2)?;
        let conv2 = StridedConv2d::new(&mut p, names.conv2, down(l[1], l[1], 3), pt)?;
        lstm(&mut p, 2, l[1])?;
        norm(&mut p, 3, l[2], s / 4)?;
        lstm(&mut p, 3, l[2])?;
        norm(&mut p, 4, l[3], s / 4)?;
        let conv3 = StridedConv2d::new(&mut p, names.conv3, down(l[3], l[3], 3), pt)?;
        let conv4 = Conv2d::new(&mut p, names.conv4, sa + l[3], l[3], 1)?;
        lstm(&mut p, 4, l[3])?;
        norm(&mut p, 5, l[4], s / 8)?;
        let convt1 = ConvTranspose2d::new(&mut p, names.convt[0], up(l[4]), pt)?;
        lstm(&mut p, 5, l[4])?;
        norm(&mut p, 6, l[5], s / 4)?;
        let skip1 = l[5] + l[1];
        let convt2 = ConvTranspose2d::new(&mut p, names.convt[1], up(skip1), pt)?;
        lstm(&mut p, 6, skip1)?;
        norm(&mut p, 7, l[6], s / 2)?;
        let skip0 = l[6] + 32;
        let convt3 = ConvTranspose2d::new(&mut p, names.convt[2], up(skip0), pt)?;
        norm(&mut p, 8, skip0, s)?;
        // The authors' 1×1 output layers are Deconvolution2D: weights [in, out, 1, 1].
        let one_by_one = |p: &mut ParamStore, name: &str, out_ch: usize| {
            if authors {
                Conv2d::transposed_1x1(p, name, skip0, out_ch)
            } else {
                Conv2d::new(p, name, skip0, out_ch, 1)
            }
        };
        let convt4 = one_by_one(&mut p, names.convt4, CHANNELS)?;
        let bottleneck = (s / 8).pow(2) * l[4];
        let cdna_params =
            Linear::new(&mut p, names.cdna_params, bottleneck, o.kernels * o.kernel_size * o.kernel_size)?;
        let masks = o.kernels + 1 + usize::from(o.compositing == Compositing::All);
        let convt7 = one_by_one(&mut p, names.convt7, masks)?;
        let state_pred = Linear::new(&mut p, names.state_pred, sa, cfg.pose_dim)?;
        if authors {
            let n = names;
            let lstm_convs = n.lstms.map(|l| format!("{l}.conv"));
            let layers = [n.enc0, n.conv2, n.conv3, n.conv4, n.convt4, n.convt7, n.cdna_params, n.state_pred];
            for layer in layers.into_iter().chain(n.convt).chain(lstm_convs.iter().map(String::as_str)) {
                chainer_names(&mut p, layer, ["W", "b"])?;
            }
            for layer in n.norms {
                chainer_names(&mut p, layer, ["gamma", "beta"])?;
            }
        }
        let info = ModelInfo {
            name: "cdna".into(),
            display_name: "CDNA".into(),
            representation: Representation::Image { size: o.image_size },
            features: Features { action_conditioned: true, optical_flow: true, image: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::Mse, epochs: 5, learning_rate: 1e-3, batch_size: 8 },
            residual: false,
        };
        Ok(Cdna {
            info,
            enc0,
            lstms,
            norms,
            conv2,
            conv3,
            conv4,
            convt1,
            convt2,
            convt3,
            convt4,
            convt7,
            cdna_params,
            state_pred,
            kernel_size: o.kernel_size,
            kernels: o.kernels,
            compositing: o.compositing,
            schedsamp_k: o.schedsamp_k,
            conventions: cfg.conventions,
            seed: cfg.seed,
            step: AtomicU64::new(0),
            varmap: p.into_varmap(),
        })
    }

    /// A strided convolution `layer` (k×k, stride 2) on `x`: padded as TensorFlow's "SAME"
    /// in the harness's layout, by the layer's own symmetric padding in the authors'.
    fn down(&self, layer: &StridedConv2d, x: &Tensor, k: usize, mode: Mode) -> Result<Tensor> {
        match self.conventions {
            Conventions::Harness => layer.forward(&pad_same(x, k, 2)?, mode),
            Conventions::Authors => layer.forward(x, mode),
        }
    }

    /// A transposed convolution `layer` (3×3, stride 2) on `x` to twice its side: TensorFlow's
    /// "SAME" crop in the harness's layout; the authors' layer (padding 1, output padding 1)
    /// gives that side itself.
    fn up(&self, layer: &ConvTranspose2d, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match self.conventions {
            Conventions::Harness => transposed_same(layer, x, mode),
            Conventions::Authors => layer.forward(x, mode),
        }
    }

    /// The state chain s_0 = p_0, s_{i+1} = state_pred([p_{i+1}, s_i]) for i = 0 .. c+h-2:
    /// c + h tensors `[B, P]`.
    fn states(&self, batch: &Batch, fc: &BoundLinear) -> Result<Vec<Tensor>> {
        let steps = batch.context + batch.horizon;
        let poses = batch.poses.narrow(1, 0, steps)?.transpose(0, 1)?.contiguous()?;
        let mut states = vec![poses.get(0)?];
        for i in 0..steps - 1 {
            let sa = Tensor::cat(&[&poses.get(i + 1)?, &states[i]], 1)?;
            states.push(fc.forward(&sa)?);
        }
        Ok(states)
    }

    /// The scheduled-sampling masks of one training batch at the current step: for each of
    /// the h − 1 horizon input steps, round(B·p) windows drawn at random get 1.
    fn truth_masks(&self, b: usize, h: usize, device: &candle_core::Device) -> Result<Vec<Tensor>> {
        let step = self.step.load(Ordering::Relaxed);
        let n_truth = (b as f64 * ground_truth_probability(self.schedsamp_k, step)).round() as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(step);
        (0..h.saturating_sub(1))
            .map(|_| {
                let mut idx: Vec<usize> = (0..b).collect();
                idx.shuffle(&mut rng);
                let mut m = vec![0f32; b];
                idx[..n_truth.min(b)].iter().for_each(|&i| m[i] = 1.0);
                Tensor::from_vec(m, b, device)
            })
            .collect()
    }

    /// The h predicted frames `[B, h, 3, S, S]` and the c + h states of the chain; in
    /// [`Mode::Train`] with scheduled sampling (when k > 0), else closed-loop.
    fn run(&self, batch: &Batch, mode: Mode) -> Result<(Tensor, Vec<Tensor>)> {
        let fc = self.state_pred.bind(mode)?;
        let states = self.states(batch, &fc)?;
        let cell = self.cell(mode, &states)?;
        let frames = match mode {
            Mode::Train if self.schedsamp_k > 0.0 => {
                let masks = self.truth_masks(batch.len(), batch.horizon, batch.frames.device())?;
                rollout_scheduled(&cell, batch, &masks)?
            }
            _ => rollout(&cell, batch)?,
        };
        Ok((frames, states))
    }

    /// The image layers bound for one rollout in `mode`, with the state chain `states`.
    fn cell<'a>(&'a self, mode: Mode, states: &'a [Tensor]) -> Result<CdnaCell<'a>> {
        Ok(CdnaCell {
            model: self,
            mode,
            lstms: self.lstms.iter().map(|l| l.bind(mode)).collect::<Result<_>>()?,
            conv4: self.conv4.bind(mode)?,
            convt4: self.convt4.bind(mode)?,
            convt7: self.convt7.bind(mode)?,
            cdna_params: self.cdna_params.bind(mode)?,
            states,
        })
    }

    /// The predicted states s_c .. s_{c+h-1} `[B, h, P]` of a chain from [`Cdna::run`].
    fn horizon_states(batch: &Batch, states: &[Tensor]) -> Result<Tensor> {
        Tensor::stack(&states[batch.context..batch.context + batch.horizon], 1)
    }
}

/// Pads `x` `[B, C, H, W]` as TensorFlow's "SAME" for a k×k kernel with `stride`: total
/// max((⌈H/s⌉ − 1)·s + k − H, 0), the smaller half before.
fn pad_same(x: &Tensor, k: usize, stride: usize) -> Result<Tensor> {
    let mut x = x.clone();
    for dim in [2, 3] {
        let n = x.dims()[dim];
        let total = ((n.div_ceil(stride) - 1) * stride + k).saturating_sub(n);
        x = x.pad_with_zeros(dim, total / 2, total - total / 2)?;
    }
    Ok(x)
}

/// A "SAME" transposed convolution of stride 2: the unpadded one, cropped to 2H × 2W from
/// the start (TensorFlow's alignment for odd kernels: no padding before).
fn transposed_same(layer: &ConvTranspose2d, x: &Tensor, mode: Mode) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    layer.forward(x, mode)?.narrow(2, 0, 2 * h)?.narrow(3, 0, 2 * w)
}

/// Softmax over dim 1 (the masks) from primitive ops (candle_nn's softmax has no gradient); the detached
/// maximum only shifts the logits.
pub fn softmax_channels(x: &Tensor) -> Result<Tensor> {
    let e = x.broadcast_sub(&x.max_keepdim(1)?.detach())?.exp()?;
    e.broadcast_div(&e.sum_keepdim(1)?)
}

/// The authors' masks from their logits `[B, M, H, W]`: their code reshapes the NCHW array to
/// `[B·H·W, M]` and takes the softmax of each row, so each softmax runs over M consecutive
/// values in memory order (mostly along a row of one channel), not over the M channels at one
/// pixel; reshaped back to `[B, M, H, W]`.
pub fn authors_masks(logits: &Tensor) -> Result<Tensor> {
    let (b, m, h, w) = logits.dims4()?;
    softmax_channels(&logits.contiguous()?.reshape((b * h * w, m))?)?.reshape((b, m, h, w))
}

/// A frame `[B, C, S, S]` of ours as the authors' CDNA sees it: their formatter rotates the
/// resized image by `np.rot90(k=1)` (their frame at row i, column j is ours at row j,
/// column S − 1 − i) and their loader keeps that orientation.
pub fn to_authors_frame(x: &Tensor) -> Result<Tensor> {
    mirror_width(&x.contiguous()?)?.transpose(2, 3)?.contiguous()
}

/// The inverse of [`to_authors_frame`]: the authors' frame back in ours.
pub fn from_authors_frame(x: &Tensor) -> Result<Tensor> {
    mirror_width(&x.transpose(2, 3)?.contiguous()?)
}

/// The CDNA kernels from the flattened bottleneck: `[B, N, k, k]`, each non-negative
/// (relu(x − 1e-12) + 1e-12) and summing to 1.
pub fn normalised_kernels(raw: &Tensor, kernels: usize, k: usize) -> Result<Tensor> {
    let b = raw.dims2()?.0;
    let positive = ((raw.reshape((b, kernels, k * k))? - RELU_SHIFT)?.relu()? + RELU_SHIFT)?;
    positive.broadcast_div(&positive.sum_keepdim(D::Minus1)?)?.reshape((b, kernels, k, k))
}

/// CDNA's layers bound for one forward pass, with the precomputed state chain.
struct CdnaCell<'a> {
    model: &'a Cdna,
    mode: Mode,
    lstms: Vec<BoundConvLstmCell>,
    conv4: BoundConv2d,
    convt4: BoundConv2d,
    convt7: BoundConv2d,
    cdna_params: BoundLinear,
    states: &'a [Tensor],
}

impl CdnaCell<'_> {
    /// ConvLSTM `i` on `x`, then its layer norm (the state keeps the un-normalised h, as
    /// Finn's `lstm_state`).
    fn lstm(&self, i: usize, x: &Tensor, s: &ConvLstmState) -> Result<(Tensor, ConvLstmState)> {
        let next = self.lstms[i].step(&[Channels::All(x)], s)?;
        let h = next.h()?.expect("a ConvLSTM step gives a non-zero state");
        Ok((self.model.norms[i + 1].forward(&h, self.mode)?, next))
    }

    /// The input frame in the model's orientation (rotated under the authors' conventions).
    fn oriented(&self, x: &Tensor) -> Result<Tensor> {
        match self.model.conventions {
            Conventions::Authors => to_authors_frame(x),
            Conventions::Harness => Ok(x.clone()),
        }
    }

    /// One step's recurrent part on `x` (in the model's orientation): the encoder's first
    /// output, the normalised h of ConvLSTMs 5 and 7 and the new state.
    fn recur(&self, x: &Tensor, action: &Tensor, s: (Vec<ConvLstmState>, usize)) -> Result<Recurrence> {
        let (m, mode) = (self.model, self.mode);
        let authors = m.conventions == Conventions::Authors;
        let (st, i) = s;
        let state_action = Tensor::cat(&[action, &self.states[i]], 1)?;
        let enc0 = m.norms[0].forward(&m.down(&m.enc0, x, 5, mode)?, mode)?.relu()?;
        let (hidden1, s1) = self.lstm(0, &enc0, &st[0])?;
        let (hidden2, s2) = self.lstm(1, &hidden1, &st[1])?;
        let enc1 = m.down(&m.conv2, &hidden2, 3, mode)?.relu()?;
        let (hidden3, s3) = self.lstm(2, &enc1, &st[2])?;
        let (hidden4, s4) = self.lstm(3, &hidden3, &st[3])?;
        let enc2 = m.down(&m.conv3, &hidden4, 3, mode)?.relu()?;
        let enc3 = if authors {
            // concat(enc2, smeared [action, state]), the image first, as their code.
            let (b, n, (h, w)) = (enc2.dims()[0], state_action.dims()[1], (enc2.dims()[2], enc2.dims()[3]));
            let smear = state_action.reshape((b, n, 1, 1))?.broadcast_as((b, n, h, w))?;
            self.conv4.forward_relu(&[Channels::All(&Tensor::cat(&[&enc2, &smear], 1)?)])?
        } else {
            self.conv4.forward_relu(&[Channels::Constant(&state_action), Channels::All(&enc2)])?
        };
        let (hidden5, s5) = self.lstm(4, &enc3, &st[4])?;
        let enc4 = m.up(&m.convt1, &hidden5, mode)?.relu()?;
        let (hidden6, s6) = self.lstm(5, &enc4, &st[5])?;
        let enc5 = m.up(&m.convt2, &Tensor::cat(&[&hidden6, &enc1], 1)?, mode)?.relu()?;
        let (hidden7, s7) = self.lstm(6, &enc5, &st[6])?;
        Ok(Recurrence { enc0, hidden5, hidden7, state: (vec![s1, s2, s3, s4, s5, s6, s7], i + 1) })
    }
}

/// What [`CdnaCell::recur`] gives the rest of a step.
struct Recurrence {
    enc0: Tensor,
    hidden5: Tensor,
    hidden7: Tensor,
    state: (Vec<ConvLstmState>, usize),
}

impl RecurrentCell for CdnaCell<'_> {
    /// The seven ConvLSTM states and the step index (into the state chain).
    type State = (Vec<ConvLstmState>, usize);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((vec![ConvLstmState::zero(); LSTM_SIZE.len()], 0))
    }

    fn step(&self, x: &Tensor, action: &Tensor, _state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let (m, mode) = (self.model, self.mode);
        let authors = m.conventions == Conventions::Authors;
        let x = self.oriented(x)?;
        let Recurrence { enc0, hidden5, hidden7, state } = self.recur(&x, action, s)?;
        let enc6 = m.up(&m.convt3, &Tensor::cat(&[&hidden7, &enc0], 1)?, mode)?;
        let enc6 = m.norms[8].forward(&enc6, mode)?.relu()?;
        let generated = candle_nn::ops::sigmoid(&self.convt4.forward_relu(&[Channels::All(&enc6)])?)?;

        let b = x.dims()[0];
        let raw = self.cdna_params.forward(&hidden5.flatten_from(1)?)?;
        let kernels = normalised_kernels(&raw, m.kernels, m.kernel_size)?;
        let used = match m.compositing {
            Compositing::Finn => m.kernels - 1,
            Compositing::All => m.kernels,
        };
        let transformed = apply_kernels(&x, &kernels.narrow(1, 0, used)?)?; // [B, used, 3, S, S]
        let logits = self.convt7.forward_relu(&[Channels::All(&enc6)])?; // [B, used + 2, S, S]
        let candidates = Tensor::cat(&[&x.unsqueeze(1)?, &generated.unsqueeze(1)?, &transformed], 1)?;
        let y = if authors {
            candidates.broadcast_mul(&authors_masks(&logits)?.unsqueeze(2)?)?.sum(1)?
        } else if crate::ops::path::fast(&candidates) {
            composite(&candidates, &logits)?
        } else {
            candidates.broadcast_mul(&softmax_channels(&logits)?.unsqueeze(2)?)?.sum(1)?
        };
        debug_assert_eq!(y.dims()[0], b);
        let y = if authors { from_authors_frame(&y)? } else { y };
        Ok((y, state))
    }

    /// The encoder, the seven ConvLSTMs and the decoder up to ConvLSTM 7; the image, the
    /// kernels and the masks only in [`RecurrentCell::step`].
    fn advance(&self, x: &Tensor, action: &Tensor, _state_pose: &Tensor, s: Self::State) -> Result<Self::State> {
        Ok(self.recur(&self.oriented(x)?, action, s)?.state)
    }
}

impl Model for Cdna {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        Ok(self.run(batch, mode)?.0)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }

    /// `kind` over the predicted frames (MSE in the study) + 1e-4 · MSE of the predicted
    /// states against the true poses p_c .. p_{c+h-1}.
    fn training_loss(&self, batch: &Batch, kind: LossKind) -> Result<Tensor> {
        let (frames, states) = self.run(batch, Mode::Train)?;
        let frame_loss = crate::nn::loss::horizon_loss(kind, &frames, &batch.target()?)?;
        let predicted = Cdna::horizon_states(batch, &states)?;
        let truth = batch.poses.narrow(1, batch.context, batch.horizon)?.to_dtype(DType::F32)?;
        let state_loss = (predicted - truth)?.sqr()?.mean_all()?;
        frame_loss + (state_loss * STATE_LOSS_WEIGHT)?
    }

    fn set_training_step(&self, step: u64) {
        self.step.store(step, Ordering::Relaxed);
    }

    /// Chainer's npz: the authors' trainer saves CDNA with `serializers.save_npz`.
    fn authors_format(&self) -> AuthorsFormat {
        AuthorsFormat::ChainerNpz
    }

    /// In the authors' layout the weights are their class's, by its link paths. The
    /// harness's layout (Finn's TensorFlow graph: asymmetric "SAME" padding of the strided
    /// and transposed convolutions, layer norms per channel, gates i, f, o, g) computes
    /// another function than any weights of their class, so it has no export in their
    /// conventions.
    fn authors_weights(&self, named: Vec<(String, Tensor)>) -> anyhow::Result<Vec<(String, Tensor)>> {
        anyhow::ensure!(
            self.conventions == Conventions::Authors,
            "model cdna: trained in the harness's layout (Finn's TensorFlow graph: asymmetric \"SAME\" padding, \
             layer norms per channel), which the authors' Chainer class cannot compute; train it with \
             `conventions: authors` to run it in their code, or export it with --conventions harness"
        );
        Ok(named)
    }
}

#[cfg(test)]
mod tests {
    use super::{softmax_channels, Cdna};
    use crate::models::model::{Conventions, ModelConfig};
    use crate::nn::rollout::checks::{assert_advance_is_step, batch};
    use crate::nn::Mode;
    use crate::ops::composite::composite;
    use candle_core::{Device, Tensor, Var};

    fn random(dims: &[usize], seed: u64) -> Var {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| crate::common::random::standard_normal(&mut rng) as f32 * 1.5 + 0.3).collect();
        Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        let (a, b): (Vec<f32>, Vec<f32>) =
            (a.flatten_all().unwrap().to_vec1().unwrap(), b.flatten_all().unwrap().to_vec1().unwrap());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn composite_matches_candles_ops_values_and_gradients() {
        let (cand, logits) = (random(&[2, 5, 3, 4, 6], 1), random(&[2, 5, 4, 6], 2));
        let w = random(&[2, 3, 4, 6], 3); // a loss Σ w·y weighs every output differently
        let ours = composite(cand.as_tensor(), logits.as_tensor()).unwrap();
        let masks = softmax_channels(logits.as_tensor()).unwrap();
        let reference = cand.as_tensor().broadcast_mul(&masks.unsqueeze(2).unwrap()).unwrap().sum(1).unwrap();
        assert!(max_diff(&ours, &reference) < 1e-5, "values differ by {}", max_diff(&ours, &reference));
        let g1 = (&ours * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&reference * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&cand, &logits] {
            let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
            assert!(max_diff(a, b) < 1e-5, "gradient differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn context_steps_without_the_image_and_masks_change_nothing() {
        for conventions in [Conventions::Harness, Conventions::Authors] {
            let mut options = serde_yaml_ng::Mapping::new();
            options.insert("image_size".into(), 8.into());
            let model = Cdna::new(&ModelConfig { conventions, options, ..ModelConfig::study() }).unwrap();
            let batch = batch(2, &[3, 8, 8], 6, 3);
            let states = model.states(&batch, &model.state_pred.bind(Mode::Train).unwrap()).unwrap();
            assert_advance_is_step(&model.cell(Mode::Train, &states).unwrap(), &batch, Some(&model.varmap));
        }
    }

    #[test]
    fn composite_rejects_masks_that_do_not_fit() {
        let (cand, logits) = (random(&[2, 5, 3, 4, 6], 1), random(&[2, 4, 4, 6], 2));
        let err = composite(cand.as_tensor(), logits.as_tensor()).unwrap_err();
        assert!(
            err.to_string().contains("composite: candidates [2, 5, 3, 4, 6] and mask logits [2, 4, 4, 6]"),
            "{err}"
        );
    }
}

//! Every stride-1 "same" convolution of the study's image models with a 3×3 or 5×5 kernel
//! (the Winograd cases), at the study's image sizes: shared by `tests/winograd.rs` (accuracy)
//! and `benchmarks/winograd.rs` (speed, and the table that chooses the path).

use candle_core::{DType, Device, Tensor, Var};
use tactile_bench::ops::conv::{conv2d, conv_lstm_step, Channels, ConvLstmState, ConvWeights};

/// One layer: a convolution, or a ConvLSTM step (its input planes and `hidden` state
/// channels, `4·hidden` outputs), with the constant planes it reads first.
#[derive(Debug, Clone, Copy)]
pub struct LayerShape {
    /// `model layer`.
    pub name: &'static str,
    /// Kernel side.
    pub k: usize,
    /// Constant input planes (the tiled [state, action]).
    pub constants: usize,
    /// Input planes read from a tensor.
    pub planes: usize,
    /// Output channels (ConvLSTM: 4·hidden).
    pub cout: usize,
    /// Image side.
    pub size: usize,
    /// ConvLSTM hidden channels (0: a plain convolution).
    pub hidden: usize,
    /// The study's batch for the model.
    pub batch: usize,
}

const fn conv(name: &'static str, k: usize, planes: usize, cout: usize, size: usize, batch: usize) -> LayerShape {
    LayerShape { name, k, constants: 0, planes, cout, size, hidden: 0, batch }
}

const fn lstm(
    name: &'static str,
    k: usize,
    constants: usize,
    planes: usize,
    hidden: usize,
    size: usize,
    batch: usize,
) -> LayerShape {
    LayerShape { name, k, constants, planes, cout: 4 * hidden, size, hidden, batch }
}

/// The layers, model by model (ACTVP and the PMN family: batch 32, 32×32 images; CDNA:
/// batch 8, 64×64 images; SVG-LP has none: its convolutions are 4×4, stride 2).
pub const LAYERS: [LayerShape; 19] = [
    lstm("actvp convlstm1", 3, 0, 3, 12, 32, 32),
    lstm("actvp convlstm2", 3, 12, 12, 24, 32, 32),
    conv("actvp conv1", 5, 27, 24, 32, 32),
    conv("actvp conv2", 5, 24, 3, 32, 32),
    conv("pmn conv1", 3, 3, 32, 32, 32),
    conv("pmn conv2", 3, 32, 64, 16, 32),
    lstm("pmn convlstm1", 3, 0, 64, 32, 8, 32),
    lstm("pmn convlstm2", 3, 0, 32, 32, 8, 32),
    lstm("pmn-ac convlstm2", 3, 12, 32, 32, 8, 32),
    conv("pmn upconv1", 3, 32, 32, 8, 32),
    conv("pmn upconv2", 3, 64, 32, 16, 32),
    conv("pmn outconv", 3, 32, 3, 32, 32),
    lstm("cdna state1", 5, 0, 32, 32, 32, 8),
    lstm("cdna state2", 5, 0, 32, 32, 32, 8),
    lstm("cdna state3", 5, 0, 32, 64, 16, 8),
    lstm("cdna state4", 5, 0, 64, 64, 16, 8),
    lstm("cdna state5", 5, 0, 64, 128, 8, 8),
    lstm("cdna state6", 5, 0, 128, 64, 16, 8),
    lstm("cdna state7", 5, 0, 96, 32, 32, 8),
];

/// Deterministic values in [-1, 1).
pub fn values(dims: &[usize], seed: u64) -> Tensor {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n as u64).map(|i| ((i * 2654435761 + seed * 40503) % 2003) as f32 / 1001.5 - 1.0).collect();
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// The layer's output and the gradients of Σ r·output with respect to the input, weight and
/// bias, for `steps` uses of one binding of the weights as in a rollout: a convolution
/// applied `steps` times to the input (the outputs summed), a ConvLSTM `steps` steps from the
/// zero state (the last state's h and c).
pub fn forward_backward(s: &LayerShape, batch: usize, steps: usize) -> Vec<(&'static str, Tensor)> {
    let in_ch = s.constants + s.planes + s.hidden;
    let x = Var::from_tensor(&values(&[batch, s.planes, s.size, s.size], 1)).unwrap();
    let scale = 1.0 / ((in_ch * s.k * s.k) as f64).sqrt();
    let w = Var::from_tensor(&(values(&[s.cout, in_ch, s.k, s.k], 2) * scale).unwrap()).unwrap();
    let b = Var::from_tensor(&(values(&[s.cout], 3) * scale).unwrap()).unwrap();
    let constants = values(&[batch, s.constants], 4);
    let weights = ConvWeights::new(w.as_tensor(), b.as_tensor()).unwrap();
    let mut inputs = Vec::new();
    if s.constants > 0 {
        inputs.push(Channels::Constant(&constants));
    }
    inputs.push(Channels::All(x.as_tensor()));
    let y = if s.hidden == 0 {
        let outputs: Vec<Tensor> = (0..steps).map(|_| conv2d(&weights, &inputs, false).unwrap()).collect();
        Tensor::stack(&outputs, 0).unwrap().sum(0).unwrap()
    } else {
        let mut state = ConvLstmState::zero();
        for _ in 0..steps {
            state = conv_lstm_step(&weights, s.hidden, &inputs, &state).unwrap();
        }
        Tensor::cat(&[state.h().unwrap().unwrap(), state.c().unwrap().unwrap()], 1).unwrap()
    };
    let r = values(y.dims(), 5);
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = |v: &Var| grads.get(v.as_tensor()).expect("a gradient").clone();
    vec![("output", y.clone()), ("input gradient", g(&x)), ("weight gradient", g(&w)), ("bias gradient", g(&b))]
}

/// max |a − b| / max |b|.
pub fn relative(a: &Tensor, b: &Tensor) -> f32 {
    let diff =
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_dtype(DType::F32).unwrap().to_scalar::<f32>().unwrap();
    let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    diff / scale.max(f32::MIN_POSITIVE)
}

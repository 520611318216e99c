//! A dedicated inference path for recurrent models: the same weights as the candle model,
//! copied once into plain f32 buffers, and one step of the model over many windows at once
//! on preallocated buffers (no tensor, no allocation per step).
//!
//! A model offers it through [`Model::fast_recurrent`](crate::models::Model::fast_recurrent);
//! the streaming predictor ([`crate::stream`]) drives it with the rollout rules of
//! [`rollout`](super::rollout). The building blocks here ([`FastLinear`], [`FastLstm`], on the
//! matrix kernel [`matmul_acc`]) follow the candle layers [`Linear`](super::linear::Linear)
//! and [`Lstm`](super::lstm::Lstm): PyTorch's
//! weight layout and gate order (i, f, g, o), the two LSTM biases summed, and the same
//! activation formulas as the fused CPU LSTM operations.

use crate::ops::lstm_gates::{activate_gates, update_cell};
use crate::ops::small_gemm::{matmul_acc, transpose};
use anyhow::Context;
use candle_nn::VarMap;

/// One step of a recurrent model on plain f32 buffers, for `n` windows at once.
///
/// Rows are windows: `x` and `out` are `[n, frame_len]`, `action` and `state_pose` are
/// `[n, pose_len]`, `state` is `[n, state_len]` and is updated in place. The all-zero state
/// buffer is the state at the start of every window. A step reads the inputs of row r only
/// to compute row r, so rows may be at any point of their own windows.
pub trait FastRecurrent: Send {
    /// Values per frame (48 for taxel models).
    fn frame_len(&self) -> usize;
    /// Values per pose.
    fn pose_len(&self) -> usize;
    /// Values of one window's recurrent state.
    fn state_len(&self) -> usize;
    /// Makes room for steps of up to `rows` windows, so that [`FastRecurrent::step`] does
    /// not allocate.
    fn reserve(&mut self, rows: usize);
    /// One step of `x.len() / frame_len` windows: input frame, action p_{i+1}, state pose p_0
    /// and state in; predicted next frame out, state updated.
    fn step(&mut self, x: &[f32], action: &[f32], state_pose: &[f32], state: &mut [f32], out: &mut [f32]);
}

/// The values of variable `name` of `varmap` and its shape.
pub fn varmap_values(varmap: &VarMap, name: &str) -> anyhow::Result<(Vec<f32>, Vec<usize>)> {
    let data = varmap.data().lock().expect("varmap lock");
    let var = data.get(name).with_context(|| format!("fast inference: the model has no variable {name}"))?;
    let t = var.as_tensor();
    let values = t.flatten_all()?.to_vec1::<f32>().with_context(|| format!("fast inference: reading {name}"))?;
    Ok((values, t.dims().to_vec()))
}

/// A weight matrix `[out, in]` of `varmap` (PyTorch layout), transposed to `[in, out]`.
fn weight_t(varmap: &VarMap, name: &str) -> anyhow::Result<(Vec<f32>, usize, usize)> {
    let (w, dims) = varmap_values(varmap, name)?;
    let [out_dim, in_dim] = dims[..] else {
        anyhow::bail!("fast inference: {name} has shape {dims:?}, expected [out, in]")
    };
    Ok((transpose(&w, out_dim, in_dim), in_dim, out_dim))
}

/// A vector of `len` values of `varmap`.
fn vector(varmap: &VarMap, name: &str, len: usize) -> anyhow::Result<Vec<f32>> {
    let (v, dims) = varmap_values(varmap, name)?;
    anyhow::ensure!(dims == [len], "fast inference: {name} has shape {dims:?}, expected [{len}]");
    Ok(v)
}

/// Alternates the direction in which a layer's products sweep their weight columns, one
/// product forward, the next backward: a control step reads ACTP's 2.5 MB of weights 11 times,
/// more than a core's L2 holds, and a sweep that starts where the last one ended finds its
/// most recently read weights still in L2 (a same-direction sweep finds none). Sums are the
/// same either way.
#[derive(Debug, Default)]
struct Sweep(std::cell::Cell<bool>);

impl Sweep {
    /// The direction of this product (true: backward), flipping it for the next.
    fn next(&self) -> bool {
        let reverse = self.0.get();
        self.0.set(!reverse);
        reverse
    }
}

/// A [`Linear`](super::linear::Linear) layer as plain f32: `y = x·Wᵀ + b`.
pub struct FastLinear {
    weight_t: Vec<f32>,
    /// Direction of the next product's column sweep ([`Sweep`]).
    sweep: Sweep,
    bias: Vec<f32>,
    in_dim: usize,
    out_dim: usize,
}

impl FastLinear {
    /// Copies `<name>.weight` and `<name>.bias` from `varmap`.
    pub fn from_varmap(varmap: &VarMap, name: &str) -> anyhow::Result<Self> {
        let (weight_t, in_dim, out_dim) = weight_t(varmap, &format!("{name}.weight"))?;
        let bias = vector(varmap, &format!("{name}.bias"), out_dim)?;
        Ok(FastLinear { weight_t, sweep: Sweep::default(), bias, in_dim, out_dim })
    }

    /// Inputs per row.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Outputs per row.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// `out[r] = x[r]·Wᵀ + b` for `rows` rows; row r of `x` starts at `r·x_stride`, `out` is
    /// `[rows, out]`.
    pub fn forward(&self, x: &[f32], x_stride: usize, rows: usize, out: &mut [f32]) {
        let out = &mut out[..rows * self.out_dim];
        for row in out.chunks_exact_mut(self.out_dim) {
            row.fill(0.0);
        }
        matmul_acc(x, x_stride, rows, self.in_dim, &self.weight_t, self.out_dim, out, self.sweep.next());
        for row in out.chunks_exact_mut(self.out_dim) {
            for (v, &b) in row.iter_mut().zip(&self.bias) {
                *v += b;
            }
        }
    }
}

/// An [`Lstm`](super::lstm::Lstm) layer as plain f32: gates i, f, g, o; the two biases
/// summed as in [`super::lstm::BoundLstm`].
pub struct FastLstm {
    w_ih_t: Vec<f32>,
    w_hh_t: Vec<f32>,
    /// Direction of the next step's column sweeps ([`Sweep`]).
    sweep: Sweep,
    bias: Vec<f32>,
    in_dim: usize,
    hidden: usize,
}

impl FastLstm {
    /// Copies `<name>.weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0` and `bias_hh_l0` from
    /// `varmap`.
    pub fn from_varmap(varmap: &VarMap, name: &str) -> anyhow::Result<Self> {
        let (w_ih_t, in_dim, gates) = weight_t(varmap, &format!("{name}.weight_ih_l0"))?;
        let (w_hh_t, hidden, gates_hh) = weight_t(varmap, &format!("{name}.weight_hh_l0"))?;
        anyhow::ensure!(
            gates == 4 * hidden && gates_hh == gates,
            "fast inference: {name} is not an LSTM of {gates} gate rows"
        );
        let bias_ih = vector(varmap, &format!("{name}.bias_ih_l0"), gates)?;
        let bias_hh = vector(varmap, &format!("{name}.bias_hh_l0"), gates)?;
        let bias = bias_ih.iter().zip(&bias_hh).map(|(a, b)| a + b).collect();
        Ok(FastLstm { w_ih_t, w_hh_t, sweep: Sweep::default(), bias, in_dim, hidden })
    }

    /// Hidden size H.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Inputs per row.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// One step of `rows` rows. Row r's input starts at `x[r·x_stride]`; its state is
    /// `state[r·state_stride + h_at ..]` (h, H values) and `[.. + c_at ..]` (c), updated in
    /// place. `gates` is scratch of at least `rows · 4H` values, `tanh_c` of at least H.
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &self,
        x: &[f32],
        x_stride: usize,
        rows: usize,
        state: &mut [f32],
        state_stride: usize,
        (h_at, c_at): (usize, usize),
        gates: &mut [f32],
        tanh_c: &mut [f32],
    ) {
        let hd = self.hidden;
        let gates = &mut gates[..rows * 4 * hd];
        gates.fill(0.0);
        let reverse = self.sweep.next();
        matmul_acc(x, x_stride, rows, self.in_dim, &self.w_ih_t, 4 * hd, gates, reverse);
        matmul_acc(&state[h_at..], state_stride, rows, hd, &self.w_hh_t, 4 * hd, gates, reverse);
        let tanh_c = &mut tanh_c[..hd];
        for (r, act) in gates.chunks_exact_mut(4 * hd).enumerate() {
            activate_gates(act, &self.bias);
            let row = &mut state[r * state_stride..];
            // h and c are disjoint ranges of the row, in either order.
            let (c, h) = if c_at < h_at {
                let (head, tail) = row.split_at_mut(h_at);
                (&mut head[c_at..c_at + hd], &mut tail[..hd])
            } else {
                let (head, tail) = row.split_at_mut(c_at);
                (&mut tail[..hd], &mut head[h_at..h_at + hd])
            };
            update_cell(act, c, h, tanh_c);
        }
    }
}

//! ACTP's closed-loop rollout as one CPU operation with a hand-written gradient
//! (backpropagation through time), so that a training step uses every core, and ACTP's step
//! on plain f32 values ([`ActpStep`]) that both this operation and the streaming predictor
//! run.
//!
//! Step by step in candle, each of the 19 steps adds its own weight gradients into the
//! running sums (a product over only B rows per weight and step), and the work cannot be
//! spread: slicing the batch made every slice write full-size weight gradients per step
//! (`results/performance-log.md`, 2026-12-20). Here the windows are cut into fixed slices of
//! [`SLICE`] windows; each slice runs its forward pass and its backward pass through time
//! on its own (windows are independent, and these passes compute no weight gradient), and
//! then every weight gradient is one product over all T rows of a slice's windows, added
//! slice by slice, split over fixed blocks of its output rows. Nothing depends on the
//! thread count, so the numbers do not either.
//!
//! The layers and their order are those of ACTP's step (`models/actp.rs`), whose tests check
//! values and gradients against it.

use super::fastmath::tanh_in_place;
use super::gemm::{gemm_into, Mat};
use super::lstm_gates::{activate_gates, update_cell};
use super::storage::{cpu_f32, with_f32};
use crate::data::{Batch, TACTILE_DIM};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::OnceLock;

/// How many times [action, state] is repeated in the tile fed to ACTP's LSTM2.
pub const TILE_REPEATS: usize = 4;

/// Windows per slice: the unit of parallel work in both passes (a fixed size, so that the
/// thread count changes no number).
const SLICE: usize = 16;
/// Output rows per block of a weight-gradient product.
const GRAD_ROWS: usize = 100;

/// The predictions `[B, h, 48]` of ACTP's rollout over `batch` (as
/// [`rollout`](crate::nn::rollout::rollout): only the context frames and the first c + h
/// poses are read), with the parameters in the order lstm1 (weight_ih, weight_hh, bias_ih,
/// bias_hh), lstm2 (the same), fc1 (weight, bias), fc2 (weight, bias). CPU f32 only (see
/// [`super::path`]).
pub fn actp_rollout(params: &[&Tensor; 12], batch: &Batch) -> Result<Tensor> {
    batch.check_rollout()?;
    let (context, horizon) = (batch.context, batch.horizon);
    let (b, hd, p) = (batch.len(), params[1].dims2()?.1, batch.poses.dims()[2]);
    let dims = Dims { b, c: context, h: horizon, t: context + horizon - 1, sizes: Sizes { d: TACTILE_DIM, hd, p } };
    dims.check(params.iter().map(|t| (t.dims().to_vec(), t.elem_count())))?;
    let theta = pack(params)?;
    let frames = batch.frames.narrow(1, 0, context)?.flatten_all()?.to_vec1::<f32>()?;
    let poses = batch.poses.narrow(1, 0, context + horizon)?.flatten_all()?.to_vec1::<f32>()?;
    theta.apply_op1(Rollout { dims, frames, poses, saved: OnceLock::new() })
}

/// ACTP's layer sizes: frame, hidden, pose.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    d: usize,
    hd: usize,
    p: usize,
}

impl Sizes {
    /// Values of [action, state] × 4 fed to LSTM2 beside h1.
    fn tile(&self) -> usize {
        TILE_REPEATS * 2 * self.p
    }

    /// Width of LSTM2's input [h1, tile].
    fn in2(&self) -> usize {
        self.hd + self.tile()
    }

    /// Width of FC1's input [h2, x].
    fn in3(&self) -> usize {
        self.hd + self.d
    }

    /// Element counts of the twelve parameters, in [`actp_rollout`]'s order.
    fn param_sizes(&self) -> [usize; 12] {
        let (g, hd, d) = (4 * self.hd, self.hd, self.d);
        [g * d, g * hd, g, g, g * self.in2(), g * hd, g, g, hd * self.in3(), hd, d * hd, d]
    }

    /// Checks that `params` (in [`actp_rollout`]'s order) have this hidden size's sizes.
    fn check(&self, sizes: impl IntoIterator<Item = (Vec<usize>, usize)>) -> Result<()> {
        for ((dims, n), want) in sizes.into_iter().zip(self.param_sizes()) {
            if n != want {
                candle_core::bail!("ACTP: a parameter of shape {dims:?} does not fit hidden size {}", self.hd);
            }
        }
        Ok(())
    }
}

/// ACTP's step on plain f32 values for the streaming predictor: the rollout operation's own
/// [`step`], with the weights transposed once when it is built, over windows that may each be
/// at their own point of a rollout. A window's state is `[h1, c1, h2, c2]`, 4·H values; the
/// all-zero state starts a window.
pub struct ActpStep {
    sizes: Sizes,
    weights: StepWeights,
    /// This step's rows and the previous step's state, for as many windows as reserved.
    rows: Saved,
    previous: Saved,
    tanh_c: Vec<f32>,
}

impl ActpStep {
    /// Takes the twelve parameters in [`actp_rollout`]'s order, for `pose_dim` values per
    /// pose; the hidden size is that of lstm1's weight_hh.
    pub fn new(params: &[&Tensor; 12], pose_dim: usize) -> Result<Self> {
        let hd = params[1].dims2()?.1;
        let sizes = Sizes { d: TACTILE_DIM, hd, p: pose_dim };
        sizes.check(params.iter().map(|t| (t.dims().to_vec(), t.elem_count())))?;
        let theta = pack(params)?.to_vec1::<f32>()?;
        let weights = StepWeights::new(&Params::new(&theta, &sizes), &sizes);
        let empty = || Saved::zeros(&sizes, 0);
        let mut step = ActpStep { sizes, weights, rows: empty(), previous: empty(), tanh_c: vec![0.0; hd] };
        step.reserve(1);
        Ok(step)
    }

    /// Values per pose.
    pub fn pose_len(&self) -> usize {
        self.sizes.p
    }

    /// Values of one window's state.
    pub fn state_len(&self) -> usize {
        4 * self.sizes.hd
    }

    /// Makes room for steps of up to `rows` windows, so that [`ActpStep::step`] does not
    /// allocate.
    pub fn reserve(&mut self, rows: usize) {
        if self.rows.y.len() < rows * self.sizes.d {
            self.rows = Saved::zeros(&self.sizes, rows);
            self.previous = Saved::zeros(&self.sizes, rows);
        }
    }

    /// One step of `x.len() / 48` windows: input frame `x`, `action` p_{i+1}, `state_pose`
    /// p_0 and `state` in (rows of 48, P, P and 4·H values); the predicted frame into `out`,
    /// and the new state into `state`.
    pub fn step(&mut self, x: &[f32], action: &[f32], state_pose: &[f32], state: &mut [f32], out: &mut [f32]) {
        let k = self.sizes;
        let (d, hd, p, w2, w3) = (k.d, k.hd, k.p, k.in2(), k.in3());
        let n = x.len() / d;
        self.reserve(n);
        let (prev, rows) = (&mut self.previous, &mut self.rows);
        for r in 0..n {
            let st = &state[r * 4 * hd..(r + 1) * 4 * hd];
            prev.in2[r * w2..][..hd].copy_from_slice(&st[..hd]);
            prev.c1[r * hd..][..hd].copy_from_slice(&st[hd..2 * hd]);
            prev.in3[r * w3..][..hd].copy_from_slice(&st[2 * hd..3 * hd]);
            prev.c2[r * hd..][..hd].copy_from_slice(&st[3 * hd..]);
            rows.in3[r * w3 + hd..(r + 1) * w3].copy_from_slice(&x[r * d..(r + 1) * d]);
            fill_tile(&mut rows.in2[r * w2 + hd..(r + 1) * w2], &action[r * p..(r + 1) * p], &state_pose[r * p..][..p]);
        }
        let previous = Previous { in2: &prev.in2, c1: &prev.c1, in3: &prev.in3, c2: &prev.c2 };
        step(&k, &self.weights, n, rows.rows(n, &k), Some(previous), &mut self.tanh_c);
        for r in 0..n {
            let st = &mut state[r * 4 * hd..(r + 1) * 4 * hd];
            st[..hd].copy_from_slice(&rows.in2[r * w2..][..hd]);
            st[hd..2 * hd].copy_from_slice(&rows.c1[r * hd..][..hd]);
            st[2 * hd..3 * hd].copy_from_slice(&rows.in3[r * w3..][..hd]);
            st[3 * hd..].copy_from_slice(&rows.c2[r * hd..][..hd]);
        }
        out[..n * d].copy_from_slice(&rows.y[..n * d]);
    }
}

/// Sizes of one rollout: batch, context, horizon, steps T = c + h − 1, and the layers'.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    c: usize,
    h: usize,
    t: usize,
    sizes: Sizes,
}

impl std::ops::Deref for Dims {
    type Target = Sizes;

    fn deref(&self) -> &Sizes {
        &self.sizes
    }
}

impl Dims {
    /// The slices' (first window, windows).
    fn slices(&self) -> Vec<(usize, usize)> {
        (0..self.b).step_by(SLICE).map(|r0| (r0, SLICE.min(self.b - r0))).collect()
    }
}

/// The twelve parameters flattened and concatenated in [`actp_rollout`]'s order.
fn pack(params: &[&Tensor; 12]) -> Result<Tensor> {
    let flat: Vec<Tensor> = params.iter().map(|t| t.flatten_all()).collect::<Result<_>>()?;
    Tensor::cat(&flat, 0)
}

/// The parameters as slices of the packed vector.
struct Params<'a> {
    w_ih1: &'a [f32],
    w_hh1: &'a [f32],
    w_ih2: &'a [f32],
    w_hh2: &'a [f32],
    fc1_w: &'a [f32],
    fc1_b: &'a [f32],
    fc2_w: &'a [f32],
    fc2_b: &'a [f32],
    /// Each LSTM's two biases, ih then hh.
    b1: [&'a [f32]; 2],
    b2: [&'a [f32]; 2],
}

impl<'a> Params<'a> {
    fn new(theta: &'a [f32], dims: &Sizes) -> Self {
        let mut rest = theta;
        let mut next = |n: usize| {
            let (head, tail) = rest.split_at(n);
            rest = tail;
            head
        };
        let [w_ih1, w_hh1, b_ih1, b_hh1, w_ih2, w_hh2, b_ih2, b_hh2, fc1_w, fc1_b, fc2_w, fc2_b] =
            dims.param_sizes().map(&mut next);
        let (b1, b2) = ([b_ih1, b_hh1], [b_ih2, b_hh2]);
        Params { w_ih1, w_hh1, w_ih2, w_hh2, fc1_w, fc1_b, fc2_w, fc2_b, b1, b2 }
    }
}

/// What a forward step reads: the weights transposed to `[in, out]`, which its products read
/// as they are (lstm1 ih, hh; lstm2 ih, hh; fc1; fc2), each LSTM's two biases summed, and
/// the FC biases.
struct StepWeights {
    ih1: Vec<f32>,
    hh1: Vec<f32>,
    ih2: Vec<f32>,
    hh2: Vec<f32>,
    fc1: Vec<f32>,
    fc2: Vec<f32>,
    b1: Vec<f32>,
    b2: Vec<f32>,
    fc1_b: Vec<f32>,
    fc2_b: Vec<f32>,
}

impl StepWeights {
    fn new(w: &Params, dims: &Sizes) -> Self {
        let (g, hd, w2, w3) = (4 * dims.hd, dims.hd, dims.in2(), dims.in3());
        let jobs = [
            (w.w_ih1, g, dims.d),
            (w.w_hh1, g, hd),
            (w.w_ih2, g, w2),
            (w.w_hh2, g, hd),
            (w.fc1_w, hd, w3),
            (w.fc2_w, dims.d, hd),
        ];
        let mut t: Vec<Vec<f32>> = jobs.into_par_iter().map(|(m, out, inp)| transpose(m, out, inp)).collect();
        let mut take = || t.remove(0);
        let sum = |[a, b]: [&[f32]; 2]| a.iter().zip(b).map(|(x, y)| x + y).collect();
        StepWeights {
            ih1: take(),
            hh1: take(),
            ih2: take(),
            hh2: take(),
            fc1: take(),
            fc2: take(),
            b1: sum(w.b1),
            b2: sum(w.b2),
            fc1_b: w.fc1_b.to_vec(),
            fc2_b: w.fc2_b.to_vec(),
        }
    }
}

/// What the forward pass keeps of one slice for the backward pass, per row (step,
/// window): LSTM1's activated gates and cell state, LSTM2's input [h1, tile], LSTM2's gates
/// and cell state, FC1's input [h2, x], FC1's output z and the predicted frame y.
struct Saved {
    act1: Vec<f32>,
    c1: Vec<f32>,
    in2: Vec<f32>,
    act2: Vec<f32>,
    c2: Vec<f32>,
    in3: Vec<f32>,
    z: Vec<f32>,
    y: Vec<f32>,
}

impl Saved {
    /// Zeros for `rows` rows.
    fn zeros(k: &Sizes, rows: usize) -> Self {
        let (g, hd) = (4 * k.hd, k.hd);
        Saved {
            act1: vec![0.0; rows * g],
            c1: vec![0.0; rows * hd],
            in2: vec![0.0; rows * k.in2()],
            act2: vec![0.0; rows * g],
            c2: vec![0.0; rows * hd],
            in3: vec![0.0; rows * k.in3()],
            z: vec![0.0; rows * hd],
            y: vec![0.0; rows * k.d],
        }
    }

    /// The first `n` rows, as one step writes them.
    fn rows(&mut self, n: usize, k: &Sizes) -> StepRows<'_> {
        let (g, hd) = (4 * k.hd, k.hd);
        StepRows {
            act1: &mut self.act1[..n * g],
            c1: &mut self.c1[..n * hd],
            in2: &mut self.in2[..n * k.in2()],
            act2: &mut self.act2[..n * g],
            c2: &mut self.c2[..n * hd],
            in3: &mut self.in3[..n * k.in3()],
            z: &mut self.z[..n * hd],
            y: &mut self.y[..n * k.d],
        }
    }
}

/// One step's rows of `n` windows, as [`Saved`] holds them: [`step`] writes all but the
/// tile (in2's columns after h1) and x (in3's after h2), which the caller writes first.
struct StepRows<'a> {
    act1: &'a mut [f32],
    c1: &'a mut [f32],
    in2: &'a mut [f32],
    act2: &'a mut [f32],
    c2: &'a mut [f32],
    in3: &'a mut [f32],
    z: &'a mut [f32],
    y: &'a mut [f32],
}

/// The previous step's state, read by [`step`]: h1 (in2's first H columns), c1, h2 (in3's
/// first H columns) and c2.
struct Previous<'a> {
    in2: &'a [f32],
    c1: &'a [f32],
    in3: &'a [f32],
    c2: &'a [f32],
}

/// ACTP's step over `n` windows: LSTM1 on x, LSTM2 on [h1, tile], z = tanh(FC1 [h2, x]),
/// y = tanh(FC2 z). `previous` `None`: the zero state. The one step of ACTP on plain f32
/// values, which the rollout operation and the streaming predictor ([`ActpStep`]) share.
fn step(k: &Sizes, w: &StepWeights, n: usize, s: StepRows, previous: Option<Previous>, tanh_c: &mut [f32]) {
    let (d, hd, g, w2, w3) = (k.d, k.hd, 4 * k.hd, k.in2(), k.in3());
    gemm_into(n, g, d, s.act1, g, false, mat(s.in3, hd, w3), mat(&w.ih1, 0, g));
    if let Some(prev) = &previous {
        gemm_into(n, g, hd, s.act1, g, true, mat(prev.in2, 0, w2), mat(&w.hh1, 0, g));
    }
    cell_forward(s.act1, &w.b1, previous.as_ref().map(|p| p.c1), s.c1, (s.in2, w2), tanh_c);
    gemm_into(n, g, w2, s.act2, g, false, mat(s.in2, 0, w2), mat(&w.ih2, 0, g));
    if let Some(prev) = &previous {
        gemm_into(n, g, hd, s.act2, g, true, mat(prev.in3, 0, w3), mat(&w.hh2, 0, g));
    }
    cell_forward(s.act2, &w.b2, previous.as_ref().map(|p| p.c2), s.c2, (s.in3, w3), tanh_c);
    gemm_into(n, hd, w3, s.z, hd, false, mat(s.in3, 0, w3), mat(&w.fc1, 0, hd));
    add_rows(s.z, &w.fc1_b);
    tanh_in_place(s.z);
    gemm_into(n, d, hd, s.y, d, false, mat(s.z, 0, hd), mat(&w.fc2, 0, d));
    add_rows(s.y, &w.fc2_b);
    tanh_in_place(s.y);
}

/// `[out, in]` row-major → `[in, out]` row-major.
fn transpose(w: &[f32], out_dim: usize, in_dim: usize) -> Vec<f32> {
    let mut t = vec![0f32; w.len()];
    for o in 0..out_dim {
        for i in 0..in_dim {
            t[i * out_dim + o] = w[o * in_dim + i];
        }
    }
    t
}

/// Writes the tile [action, state] × [`TILE_REPEATS`] into `row`.
fn fill_tile(row: &mut [f32], action: &[f32], state: &[f32]) {
    let p = action.len();
    for rep in row.chunks_exact_mut(2 * p) {
        rep[..p].copy_from_slice(action);
        rep[p..].copy_from_slice(state);
    }
}

/// The gradients of one slice's pre-activations, per row as in [`Saved`]: LSTM1's and
/// LSTM2's gates, FC1's and FC2's outputs.
struct Deltas {
    act1: Vec<f32>,
    act2: Vec<f32>,
    z: Vec<f32>,
    y: Vec<f32>,
}

/// The operation behind [`actp_rollout`].
struct Rollout {
    dims: Dims,
    /// The context frames `[B, c, 48]` and poses `[B, c + h, P]`.
    frames: Vec<f32>,
    poses: Vec<f32>,
    /// Per slice, in order.
    saved: OnceLock<Vec<Saved>>,
}

impl CustomOp1 for Rollout {
    fn name(&self) -> &'static str {
        "actp-rollout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let k = self.dims;
        let w = StepWeights::new(&Params::new(cpu_f32(s, l, self.name())?, &k), &k);
        let slices: Vec<(Saved, Vec<f32>)> =
            k.slices().into_par_iter().map(|(r0, n)| self.forward_slice(&w, r0, n)).collect();
        let mut out = Vec::with_capacity(k.b * k.h * k.d);
        let mut saved = Vec::with_capacity(slices.len());
        for (s, o) in slices {
            out.extend_from_slice(&o);
            saved.push(s);
        }
        let _ = self.saved.set(saved);
        Ok((CpuStorage::F32(out), Shape::from((k.b, k.h, k.d))))
    }

    fn bwd(&self, theta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let k = self.dims;
        let saved =
            self.saved.get().ok_or_else(|| candle_core::Error::Msg("ACTP rollout: backward before forward".into()))?;
        let dtheta = with_f32([theta, grad], |[theta, grad]| {
            let w = Params::new(theta, &k);
            let deltas: Vec<Deltas> =
                saved.par_iter().zip(k.slices()).map(|(s, (r0, n))| self.backward_slice(&w, s, grad, r0, n)).collect();
            weight_gradients(&k, saved, &deltas)
        })?;
        Ok(Some(Tensor::from_vec(dtheta, theta.dims(), theta.device())?))
    }
}

/// The row-major matrix at `data[at..]` with row stride `rs` (a product reads as many rows
/// and columns as it needs).
fn mat(data: &[f32], at: usize, rs: usize) -> Mat<'_> {
    Mat { data: &data[at..], rs, cs: 1 }
}

/// The LSTM cell update of `n` rows: activates `act` (`[n, 4H]` pre-activations in, gates
/// out, with `bias`), then c = f·c_prev + i·g into `c` and h = o·tanh(c) into `h` (row stride
/// `h_rs`). `c_prev` `None`: the zero state. `tanh_c`: H values of scratch.
fn cell_forward(
    act: &mut [f32],
    bias: &[f32],
    c_prev: Option<&[f32]>,
    c: &mut [f32],
    (h, h_rs): (&mut [f32], usize),
    tanh_c: &mut [f32],
) {
    let hd = bias.len() / 4;
    match c_prev {
        Some(p) => c.copy_from_slice(&p[..c.len()]),
        None => c.fill(0.0),
    }
    for (r, (a, cr)) in act.chunks_exact_mut(4 * hd).zip(c.chunks_exact_mut(hd)).enumerate() {
        activate_gates(a, bias);
        update_cell(a, cr, &mut h[r * h_rs..r * h_rs + hd], tanh_c);
    }
}

/// The LSTM cell's backward pass over `n` rows: from the gradient `dh` of h and `dc` of c
/// (the later step's, updated in place to the gradient of c_prev) to the pre-activation
/// gradients `dpre` (`[n, 4H]`). `tc`: H values of scratch.
fn cell_backward(
    act: &[f32],
    c_prev: Option<&[f32]>,
    c: &[f32],
    (dh, dc): (&[f32], &mut [f32]),
    dpre: &mut [f32],
    tc: &mut [f32],
) {
    let hd = tc.len();
    for (r, (a, d)) in act.chunks_exact(4 * hd).zip(dpre.chunks_exact_mut(4 * hd)).enumerate() {
        let row = r * hd..(r + 1) * hd;
        tc.copy_from_slice(&c[row.clone()]);
        tanh_in_place(tc);
        let (dh, dc) = (&dh[row.clone()], &mut dc[row.clone()]);
        for j in 0..hd {
            let (i, f, g, o) = (a[j], a[hd + j], a[2 * hd + j], a[3 * hd + j]);
            let dcj = dh[j] * o * (1.0 - tc[j] * tc[j]) + dc[j];
            let prev = c_prev.map_or(0.0, |p| p[r * hd + j]);
            d[j] = dcj * g * i * (1.0 - i);
            d[hd + j] = dcj * prev * f * (1.0 - f);
            d[2 * hd + j] = dcj * i * (1.0 - g * g);
            d[3 * hd + j] = dh[j] * tc[j] * o * (1.0 - o);
            dc[j] = dcj * f;
        }
    }
}

impl Rollout {
    /// The forward pass of windows `r0 .. r0 + n`: what it keeps, and the predictions
    /// `[n, h, 48]`.
    fn forward_slice(&self, w: &StepWeights, r0: usize, n: usize) -> (Saved, Vec<f32>) {
        let k = self.dims;
        let (d, hd, p, g) = (k.d, k.hd, k.p, 4 * k.hd);
        let (w2, w3) = (k.in2(), k.in3());
        let mut s = Saved::zeros(&k, k.t * n);
        let mut out = vec![0f32; n * k.h * d];
        let tanh_c = &mut vec![0f32; hd];
        for i in 0..k.t {
            let (in2_done, in2) = s.in2.split_at_mut(i * n * w2);
            let (in3_done, in3) = s.in3.split_at_mut(i * n * w3);
            let (c1_done, c1) = s.c1.split_at_mut(i * n * hd);
            let (c2_done, c2) = s.c2.split_at_mut(i * n * hd);
            let (y_done, y) = s.y.split_at_mut(i * n * d);
            for r in 0..n {
                // x_i (the context frame, or the previous prediction) into in3's last 48
                // columns; the tile [action p_{i+1}, state p_0] × 4 into in2's after h1.
                let x = &mut in3[r * w3 + hd..(r + 1) * w3];
                if i < k.c {
                    x.copy_from_slice(&self.frames[((r0 + r) * k.c + i) * d..][..d]);
                } else {
                    x.copy_from_slice(&y_done[((i - 1) * n + r) * d..][..d]);
                }
                let pose = |f: usize| &self.poses[((r0 + r) * (k.c + k.h) + f) * p..][..p];
                fill_tile(&mut in2[r * w2 + hd..(r + 1) * w2], pose(i + 1), pose(0));
            }
            let previous = (i > 0).then(|| Previous {
                in2: &in2_done[(i - 1) * n * w2..],
                c1: &c1_done[(i - 1) * n * hd..],
                in3: &in3_done[(i - 1) * n * w3..],
                c2: &c2_done[(i - 1) * n * hd..],
            });
            let rows = StepRows {
                act1: &mut s.act1[i * n * g..(i + 1) * n * g],
                c1: &mut c1[..n * hd],
                in2: &mut in2[..n * w2],
                act2: &mut s.act2[i * n * g..(i + 1) * n * g],
                c2: &mut c2[..n * hd],
                in3: &mut in3[..n * w3],
                z: &mut s.z[i * n * hd..(i + 1) * n * hd],
                y: &mut y[..n * d],
            };
            step(&k, w, n, rows, previous, tanh_c);
            if i + 1 >= k.c {
                let j = i + 1 - k.c;
                for r in 0..n {
                    out[(r * k.h + j) * d..][..d].copy_from_slice(&y[r * d..(r + 1) * d]);
                }
            }
        }
        (s, out)
    }

    /// The backward pass through time of windows `r0 .. r0 + n` (saved as `s`), from the
    /// gradient of the predictions `grad` (`[B, h, 48]`).
    fn backward_slice<'a>(&self, w: &Params, s: &'a Saved, grad: &[f32], r0: usize, n: usize) -> Deltas {
        let k = self.dims;
        let (d, hd, g, w3) = (k.d, k.hd, 4 * k.hd, k.in3());
        let rows = k.t * n;
        let mut deltas = Deltas {
            act1: vec![0.0; rows * g],
            act2: vec![0.0; rows * g],
            z: vec![0.0; rows * hd],
            y: vec![0.0; rows * d],
        };
        let Deltas { act1: dp1, act2: dp2, z: dpz, y: dpy } = &mut deltas;
        let (act1, c1, act2, c2, z, y) = (&s.act1, &s.c1, &s.act2, &s.c2, &s.z, &s.y);
        let (dh1_next, dc1) = (&mut vec![0f32; n * hd], &mut vec![0f32; n * hd]);
        let (dh2_next, dc2) = (&mut vec![0f32; n * hd], &mut vec![0f32; n * hd]);
        let (dh, din3, dx_next) = (&mut vec![0f32; n * hd], &mut vec![0f32; n * w3], &mut vec![0f32; n * d]);
        let tc = &mut vec![0f32; hd];
        for i in (0..k.t).rev() {
            // Step i's rows of a saved array of `width` values per row, and step i − 1's.
            let step = |v: &'a [f32], width: usize| &v[i * n * width..(i + 1) * n * width];
            let prev = |v: &'a [f32], width: usize| (i > 0).then(|| &v[(i - 1) * n * width..i * n * width]);
            // dy: the prediction's own gradient, plus what the next step's input sends back.
            let dpy_i = &mut dpy[i * n * d..(i + 1) * n * d];
            dpy_i.fill(0.0);
            if i + 1 >= k.c {
                let j = i + 1 - k.c;
                for r in 0..n {
                    dpy_i[r * d..(r + 1) * d].copy_from_slice(&grad[((r0 + r) * k.h + j) * d..][..d]);
                }
            }
            if i + 1 < k.t && i + 1 >= k.c {
                dpy_i.iter_mut().zip(dx_next.iter()).for_each(|(a, b)| *a += b);
            }
            dpy_i.iter_mut().zip(step(y, d)).for_each(|(v, y)| *v *= 1.0 - y * y);
            // Through FC2 and FC1.
            let dpz_i = &mut dpz[i * n * hd..(i + 1) * n * hd];
            gemm_into(n, hd, d, dpz_i, hd, false, mat(dpy, i * n * d, d), mat(w.fc2_w, 0, hd));
            dpz_i.iter_mut().zip(step(z, hd)).for_each(|(v, z)| *v *= 1.0 - z * z);
            gemm_into(n, w3, hd, din3, w3, false, mat(dpz, i * n * hd, hd), mat(w.fc1_w, 0, w3));
            // LSTM2: dh2 = FC1's share + the next step's recurrence.
            for r in 0..n {
                for j in 0..hd {
                    dh[r * hd + j] = din3[r * w3 + j] + dh2_next[r * hd + j];
                }
            }
            let dp2_i = &mut dp2[i * n * g..(i + 1) * n * g];
            cell_backward(step(act2, g), prev(c2, hd), step(c2, hd), (dh, dc2), dp2_i, tc);
            if i > 0 {
                gemm_into(n, hd, g, dh2_next, hd, false, mat(dp2, i * n * g, g), mat(w.w_hh2, 0, hd));
            }
            // LSTM1: dh1 = LSTM2's input gradient (its h1 columns) + the next step's recurrence.
            gemm_into(n, hd, g, dh, hd, false, mat(dp2, i * n * g, g), mat(w.w_ih2, 0, k.in2()));
            dh.iter_mut().zip(dh1_next.iter()).for_each(|(a, b)| *a += b);
            let dp1_i = &mut dp1[i * n * g..(i + 1) * n * g];
            cell_backward(step(act1, g), prev(c1, hd), step(c1, hd), (dh, dc1), dp1_i, tc);
            if i > 0 {
                gemm_into(n, hd, g, dh1_next, hd, false, mat(dp1, i * n * g, g), mat(w.w_hh1, 0, hd));
            }
            // x_i was the previous prediction: its gradient through FC1 and LSTM1.
            if i >= k.c {
                for r in 0..n {
                    dx_next[r * d..(r + 1) * d].copy_from_slice(&din3[r * w3 + hd..(r + 1) * w3]);
                }
                gemm_into(n, d, g, dx_next, d, true, mat(dp1, i * n * g, g), mat(w.w_ih1, 0, d));
            }
        }
        deltas
    }
}

/// Adds `bias` to every row of `rows`.
fn add_rows(rows: &mut [f32], bias: &[f32]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
}

/// One weight's gradient Σ_rows δᵀ·input, over every slice's rows.
#[derive(Clone, Copy)]
struct Product {
    /// The slice's δ rows, and their width (the weight's output rows).
    delta: fn(&Deltas) -> &[f32],
    delta_width: usize,
    /// The slice's input rows, the input's first column and row stride.
    input: fn(&Saved) -> &[f32],
    at: usize,
    rs: usize,
    /// Whether the input is a recurrent state: step i's δ meets step i − 1's output.
    recurrent: bool,
}

/// Every parameter's gradient, packed as the parameters are. Each weight's is a product over
/// the rows of every slice (the recurrent weights' over the rows of steps ≥ 1), accumulated
/// slice by slice, split over fixed blocks of its output rows; each bias's is the sum of its
/// δ rows, slice by slice.
fn weight_gradients(k: &Dims, saved: &[Saved], deltas: &[Deltas]) -> Vec<f32> {
    let (d, hd, g, w2, w3) = (k.d, k.hd, 4 * k.hd, k.in2(), k.in3());
    let sizes = k.param_sizes();
    let mut out = vec![0f32; sizes.iter().sum()];
    let mut parts: Vec<&mut [f32]> = Vec::with_capacity(sizes.len());
    let mut rest = out.as_mut_slice();
    for n in sizes {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(n);
        parts.push(head);
        rest = tail;
    }
    let [w_ih1, w_hh1, b_ih1, b_hh1, w_ih2, w_hh2, b_ih2, b_hh2, fc1_w, fc1_b, fc2_w, fc2_b]: [&mut [f32]; 12] =
        parts.try_into().expect("twelve parameters");
    let product =
        |delta, delta_width, input, at, rs, recurrent| Product { delta, delta_width, input, at, rs, recurrent };
    let weights: [(&mut [f32], usize, Product); 6] = [
        (w_ih1, d, product(|l| &l.act1, g, |s| &s.in3, hd, w3, false)),
        (w_hh1, hd, product(|l| &l.act1, g, |s| &s.in2, 0, w2, true)),
        (w_ih2, w2, product(|l| &l.act2, g, |s| &s.in2, 0, w2, false)),
        (w_hh2, hd, product(|l| &l.act2, g, |s| &s.in3, 0, w3, true)),
        (fc1_w, w3, product(|l| &l.z, hd, |s| &s.in3, 0, w3, false)),
        (fc2_w, hd, product(|l| &l.y, d, |s| &s.z, 0, hd, false)),
    ];
    let mut blocks = Vec::new();
    for (dst, width, p) in weights {
        for (q, block) in dst.chunks_mut(GRAD_ROWS * width).enumerate() {
            blocks.push((block, q * GRAD_ROWS, width, p));
        }
    }
    blocks.into_par_iter().for_each(|(block, first, width, p)| {
        let m = block.len() / width;
        for (s, ((_, n), (saved, delta))) in k.slices().into_iter().zip(saved.iter().zip(deltas)).enumerate() {
            let (delta, input) = ((p.delta)(delta), (p.input)(saved));
            // Recurrent: step i ≥ 1's δ against step i − 1's state.
            let (skip, rows) = if p.recurrent { (n, (k.t - 1) * n) } else { (0, k.t * n) };
            let lhs = Mat { data: &delta[skip * p.delta_width + first..], rs: 1, cs: p.delta_width };
            gemm_into(m, width, rows, block, width, s > 0, lhs, mat(input, p.at, p.rs));
        }
    });
    for (dst, delta) in [
        (&mut *b_ih1, (|l| &l.act1) as fn(&Deltas) -> &[f32]),
        (&mut *b_ih2, |l| &l.act2),
        (fc1_b, |l| &l.z),
        (fc2_b, |l| &l.y),
    ] {
        let width = dst.len();
        for row in deltas.iter().flat_map(|l| delta(l).chunks_exact(width)) {
            dst.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        }
    }
    // The two biases of an LSTM are summed before use: the same gradient.
    b_hh1.copy_from_slice(b_ih1);
    b_hh2.copy_from_slice(b_ih2);
    out
}

//! Layers shared by every model, with weights drawn from a seeded generator.
//!
//! candle's CPU generator cannot be seeded, so every weight is drawn here from a
//! [`ChaCha8Rng`] seeded by [`ModelConfig::seed`], with PyTorch's default initialisation, and
//! registered as a [`Var`] in a [`VarMap`] under PyTorch's parameter name (`fc1.weight`,
//! `lstm1.weight_ih_l0`, ...), so a `state_dict` of the study's PyTorch models maps onto it
//! name for name.
//!
//! A layer holds its parameters; [`Linear::bind`] and [`Lstm::bind`] give the form used in a
//! forward pass. Binding in [`Mode::Eval`] detaches the weights, so evaluation builds no
//! gradient graph; binding also does once per forward pass the work every step would otherwise
//! repeat (transposed weight views, the two LSTM biases summed).

use super::{Mode, ModelConfig};
use candle_core::{CpuStorage, CustomOp2, Device, Layout, Result, Shape, Storage, Tensor, Var};
use candle_nn::VarMap;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;

/// Creates a model's parameters in construction order from one seeded generator.
pub struct ParamStore {
    varmap: VarMap,
    rng: ChaCha8Rng,
    device: Device,
    count: usize,
}

impl ParamStore {
    /// An empty store whose draws follow from `seed`.
    pub fn new(seed: u64, device: &Device) -> Self {
        ParamStore { varmap: VarMap::new(), rng: ChaCha8Rng::seed_from_u64(seed), device: device.clone(), count: 0 }
    }

    /// An empty store for the model described by `cfg` (its seed and device).
    pub fn for_config(cfg: &ModelConfig) -> Self {
        ParamStore::new(cfg.seed, &cfg.device)
    }

    /// Registers `name` as an f32 variable of `shape` drawn from U(-bound, bound), row-major,
    /// and returns its tensor (which tracks gradients). A name may be registered once.
    pub fn uniform(&mut self, name: &str, shape: &[usize], bound: f64) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let bound = bound as f32;
        let values: Vec<f32> = (0..n).map(|_| self.rng.random_range(-bound..bound)).collect();
        self.parameter(name, shape, values)
    }

    /// Registers `name` drawn from N(mean, std²) (Box-Muller on the seeded generator), as
    /// `torch.nn.init.normal_` would initialise it.
    pub fn normal(&mut self, name: &str, shape: &[usize], mean: f64, std: f64) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| (mean + std * self.standard_normal()) as f32).collect();
        self.parameter(name, shape, values)
    }

    /// Registers `name` with every value `value` (a zero bias, a unit scale).
    pub fn constant(&mut self, name: &str, shape: &[usize], value: f64) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        self.parameter(name, shape, vec![value as f32; n])
    }

    /// Registers a non-trainable buffer (batch-norm running statistics) filled with `value`:
    /// saved in checkpoints with the parameters, never given a gradient, not counted in
    /// [`ParamStore::parameter_count`]. Its name must satisfy [`is_buffer`].
    pub fn buffer(&mut self, name: &str, shape: &[usize], value: f64) -> Result<Var> {
        if !is_buffer(name) {
            candle_core::bail!("buffer {name}: buffer names end in one of {BUFFER_SUFFIXES:?}");
        }
        let n: usize = shape.iter().product();
        let var = self.insert(name, shape, vec![value as f32; n])?;
        Ok(var)
    }

    /// A standard normal draw from the store's generator ([`standard_normal`]).
    fn standard_normal(&mut self) -> f64 {
        standard_normal(&mut self.rng)
    }

    /// Registers a trainable variable with `values` and counts it.
    fn parameter(&mut self, name: &str, shape: &[usize], values: Vec<f32>) -> Result<Tensor> {
        if is_buffer(name) {
            candle_core::bail!("parameter {name}: the name is reserved for buffers");
        }
        let n = values.len();
        let var = self.insert(name, shape, values)?;
        self.count += n;
        Ok(var.as_tensor().clone())
    }

    /// Adds `name` to the variables; a name may be registered once.
    fn insert(&mut self, name: &str, shape: &[usize], values: Vec<f32>) -> Result<Var> {
        let var = Var::from_vec(values, shape, &self.device)?;
        let mut data = self.varmap.data().lock().expect("varmap lock");
        if data.contains_key(name) {
            candle_core::bail!("parameter {name} registered twice");
        }
        data.insert(name.to_string(), var.clone());
        Ok(var)
    }

    /// Adds `delta` to the values `range` (row-major) of the registered variable `name`:
    /// an initialisation offset such as a forget-gate bias of +1.
    pub fn shift(&mut self, name: &str, range: std::ops::Range<usize>, delta: f64) -> Result<()> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let var = data.get(name).ok_or_else(|| candle_core::Error::Msg(format!("shift: no parameter {name}")))?;
        let mut values = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        if range.end > values.len() {
            candle_core::bail!("shift: {name} has {} values, not {}", values.len(), range.end);
        }
        values[range].iter_mut().for_each(|v| *v += delta as f32);
        var.set(&Tensor::from_vec(values, var.shape(), &self.device)?)
    }

    /// Trainable scalars registered so far.
    pub fn parameter_count(&self) -> usize {
        self.count
    }

    /// The device parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The variables, by name.
    pub fn into_varmap(self) -> VarMap {
        self.varmap
    }
}

/// A standard normal draw from `rng`: Box-Muller on two uniform draws (the cosine branch).
/// Shared by weight initialisation and the latent noise of stochastic models.
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Name endings of non-trainable buffers (PyTorch's names for batch-norm statistics).
pub const BUFFER_SUFFIXES: [&str; 2] = [".running_mean", ".running_var"];

/// Whether the variable `name` is a buffer (see [`ParamStore::buffer`]), not a parameter.
pub fn is_buffer(name: &str) -> bool {
    BUFFER_SUFFIXES.iter().any(|s| name.ends_with(s))
}

/// How a layer's weights are initialised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// PyTorch's default: weight and bias U(-1/√fan_in, 1/√fan_in).
    PyTorch,
    /// Weight N(0, std²), bias zero (DCGAN-style initialisation, e.g. SVG's N(0, 0.02)).
    Normal {
        /// Standard deviation of the weights.
        std: f64,
    },
}

impl Init {
    /// Registers `<name>.weight` of `shape` and `<name>.bias` `[shape[0]]` (or `[bias_len]`)
    /// under this initialisation, with `fan_in` for the PyTorch bound.
    pub fn weight_and_bias(
        self,
        p: &mut ParamStore,
        name: &str,
        shape: &[usize],
        bias_len: usize,
        fan_in: usize,
    ) -> Result<(Tensor, Tensor)> {
        let (w, b) = (format!("{name}.weight"), format!("{name}.bias"));
        match self {
            Init::PyTorch => {
                let bound = 1.0 / (fan_in as f64).sqrt();
                Ok((p.uniform(&w, shape, bound)?, p.uniform(&b, &[bias_len], bound)?))
            }
            Init::Normal { std } => Ok((p.normal(&w, shape, 0.0, std)?, p.constant(&b, &[bias_len], 0.0)?)),
        }
    }
}

/// The tensor a forward pass uses for a parameter: tracked in training, detached in evaluation.
pub fn weight_for(t: &Tensor, mode: Mode) -> Tensor {
    match mode {
        Mode::Train => t.clone(),
        Mode::Eval => t.detach(),
    }
}

/// Reads a model's `options` mapping into `T` (use `#[serde(deny_unknown_fields)]` on `T`
/// so a misspelt option is an error that names the model).
pub fn parse_options<T: DeserializeOwned>(cfg: &ModelConfig, model: &str) -> anyhow::Result<T> {
    serde_yaml_ng::from_value(serde_yaml_ng::Value::Mapping(cfg.options.clone()))
        .map_err(|e| anyhow::anyhow!("options of model {model}: {e}"))
}

/// A fully connected layer `y = x·Wᵀ + b`, PyTorch's `nn.Linear` (weight `[out, in]`).
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// Registers `<name>.weight` `[out, in]` and `<name>.bias` `[out]`, both
    /// U(-1/√in, 1/√in) (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_dim: usize, out_dim: usize) -> Result<Self> {
        Linear::with_init(p, name, in_dim, out_dim, Init::PyTorch)
    }

    /// [`Linear::new`] with the weights drawn under `init`.
    pub fn with_init(p: &mut ParamStore, name: &str, in_dim: usize, out_dim: usize, init: Init) -> Result<Self> {
        let (weight, bias) = init.weight_and_bias(p, name, &[out_dim, in_dim], out_dim, in_dim)?;
        Ok(Linear { weight, bias })
    }

    /// The weight and the bias, as registered.
    pub fn parameters(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLinear> {
        Ok(BoundLinear { weight: weight_for(&self.weight, mode), bias: weight_for(&self.bias, mode) })
    }
}

/// A [`Linear`] bound for one forward pass.
pub struct BoundLinear {
    weight: Tensor,
    bias: Tensor,
}

impl BoundLinear {
    /// Applies the layer to `x`: `[B, in]` → `[B, out]`. On the CPU, a product of at most
    /// [`super::linear_op::WHOLE_PRODUCT`] multiply-adds runs as one operation
    /// ([`super::linear_op::linear`]); otherwise (and on other devices) it is a product with
    /// the transposed weight view, which gemm reads without a copy, and a broadcast addition.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (out_dim, in_dim) = self.weight.dims2()?;
        if super::op_path::fast(x) && x.dims()[0] * in_dim * out_dim <= super::linear_op::WHOLE_PRODUCT {
            return super::linear_op::linear(x, &self.weight, &self.bias);
        }
        x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
    }
}

/// One LSTM layer, PyTorch's single-layer `nn.LSTM`: two bias vectors, gates ordered
/// i, f, g, o in the `4·hidden` rows of each weight.
pub struct Lstm {
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    hidden: usize,
}

impl Lstm {
    /// Registers `<name>.weight_ih_l0` `[4H, in]`, `<name>.weight_hh_l0` `[4H, H]`,
    /// `<name>.bias_ih_l0` and `<name>.bias_hh_l0` `[4H]`, all U(-1/√H, 1/√H) (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        Lstm::with_suffix(p, name, "_l0", in_dim, hidden)
    }

    /// The same layer under `nn.LSTMCell`'s parameter names (`<name>.weight_ih`,
    /// `<name>.weight_hh`, `<name>.bias_ih`, `<name>.bias_hh`), with the same initialisation.
    pub fn cell(p: &mut ParamStore, name: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        Lstm::with_suffix(p, name, "", in_dim, hidden)
    }

    /// Registers the four tensors as `<name>.<tensor><suffix>`.
    fn with_suffix(p: &mut ParamStore, name: &str, suffix: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        let bound = 1.0 / (hidden as f64).sqrt();
        Ok(Lstm {
            weight_ih: p.uniform(&format!("{name}.weight_ih{suffix}"), &[4 * hidden, in_dim], bound)?,
            weight_hh: p.uniform(&format!("{name}.weight_hh{suffix}"), &[4 * hidden, hidden], bound)?,
            bias_ih: p.uniform(&format!("{name}.bias_ih{suffix}"), &[4 * hidden], bound)?,
            bias_hh: p.uniform(&format!("{name}.bias_hh{suffix}"), &[4 * hidden], bound)?,
            hidden,
        })
    }

    /// weight_ih, weight_hh, bias_ih and bias_hh, as registered.
    pub fn parameters(&self) -> [&Tensor; 4] {
        [&self.weight_ih, &self.weight_hh, &self.bias_ih, &self.bias_hh]
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLstm> {
        let w_hh = weight_for(&self.weight_hh, mode);
        Ok(BoundLstm {
            w_ih_t: weight_for(&self.weight_ih, mode).t()?,
            w_hh_t: w_hh.t()?,
            w_hh,
            bias: (weight_for(&self.bias_ih, mode) + weight_for(&self.bias_hh, mode))?,
            hidden: self.hidden,
        })
    }
}

/// The hidden and cell state of an LSTM layer; [`LstmState::zero`] is the all-zero state
/// (kept symbolic so the first step skips the recurrent matmul).
#[derive(Clone)]
pub struct LstmState(Option<(Tensor, Tensor)>);

impl LstmState {
    /// The zero state, for any batch size.
    pub fn zero() -> Self {
        LstmState(None)
    }
}

/// An [`Lstm`] bound for one forward pass: transposed weight views and the two biases summed.
pub struct BoundLstm {
    w_ih_t: Tensor,
    w_hh_t: Tensor,
    /// W_hh as registered, for the sequence operation (its gradient then needs no transposed
    /// copies on the way back).
    w_hh: Tensor,
    bias: Tensor,
    hidden: usize,
}

impl BoundLstm {
    /// The whole sequence `xs` (`[T, B, in]`, every input known in advance) from the zero
    /// state: the outputs h `[T, B, H]`. On the CPU the input projection is one product over
    /// all rows and the recurrence one operation ([`super::lstm_sequence`]); elsewhere it is
    /// [`BoundLstm::step`] T times.
    pub fn sequence(&self, xs: &Tensor) -> Result<Tensor> {
        let (t, b, input) = xs.dims3()?;
        if super::op_path::fast(xs) {
            let pre = xs.reshape((t * b, input))?.matmul(&self.w_ih_t)?.reshape((t, b, 4 * self.hidden))?;
            return super::lstm_sequence::lstm_sequence(&pre, &self.w_hh, &self.bias);
        }
        let mut state = LstmState::zero();
        let mut hs = Vec::with_capacity(t);
        for i in 0..t {
            let (h, next) = self.step(&xs.get(i)?, &state)?;
            hs.push(h);
            state = next;
        }
        Tensor::stack(&hs, 0)
    }

    /// One time step on `x` (`[B, in]`): returns the output h (`[B, H]`) and the new state.
    ///
    /// On the CPU the gate arithmetic runs as three fused operations with hand-written
    /// gradients ([`lstm_activations`], [`lstm_cell_state`], [`lstm_hidden`]); on other
    /// devices (or with the composed path forced, [`super::op_path`]) as composed tensor
    /// operations ([`lstm_gates_composed`]).
    pub fn step(&self, x: &Tensor, state: &LstmState) -> Result<(Tensor, LstmState)> {
        let mut pre = x.matmul(&self.w_ih_t)?;
        if let Some((h, _)) = &state.0 {
            pre = (pre + h.matmul(&self.w_hh_t)?)?;
        }
        let (h, c) = if super::op_path::fast(&pre) {
            let act = lstm_activations(&pre, &self.bias)?;
            let c_prev = match &state.0 {
                Some((_, c)) => c.clone(),
                None => Tensor::zeros((x.dims()[0], self.hidden), pre.dtype(), pre.device())?,
            };
            let c = lstm_cell_state(&act, &c_prev)?;
            (lstm_hidden(&act, &c)?, c)
        } else {
            lstm_gates_composed(&pre.broadcast_add(&self.bias)?, state.0.as_ref().map(|(_, c)| c), self.hidden)?
        };
        Ok((h.clone(), LstmState(Some((h, c)))))
    }
}

/// The LSTM gate arithmetic as composed tensor operations: from pre-activation gates
/// `[B, 4H]` (i, f, g, o, bias included) and the previous cell state (`None`: zero) to (h, c).
pub fn lstm_gates_composed(gates: &Tensor, c_prev: Option<&Tensor>, hd: usize) -> Result<(Tensor, Tensor)> {
    let input_forget = candle_nn::ops::sigmoid(&gates.narrow(1, 0, 2 * hd)?)?;
    let i = input_forget.narrow(1, 0, hd)?;
    let g = gates.narrow(1, 2 * hd, hd)?.tanh()?;
    let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
    let c = match c_prev {
        Some(c) => ((input_forget.narrow(1, hd, hd)? * c)? + (i * g)?)?,
        None => (i * g)?,
    };
    let h = (o * c.tanh()?)?;
    Ok((h, c))
}

/// The activated gates `[B, 4H]`: σ(i), σ(f), tanh(g), σ(o) of `pre + bias` (pre `[B, 4H]`,
/// bias `[4H]`), as one CPU operation with a hand-written gradient (from its output, so the
/// backward pass evaluates no exponential).
pub fn lstm_activations(pre: &Tensor, bias: &Tensor) -> Result<Tensor> {
    pre.contiguous()?.apply_op2(&bias.contiguous()?, Activations)
}

/// c' = f·c + i·g from activated gates `[B, 4H]` and the cell state c `[B, H]`, as one CPU
/// operation with a hand-written gradient.
pub fn lstm_cell_state(act: &Tensor, c: &Tensor) -> Result<Tensor> {
    act.contiguous()?.apply_op2(&c.contiguous()?, CellState)
}

/// h = o·tanh(c') from activated gates `[B, 4H]` and the new cell state c' `[B, H]`, as one
/// CPU operation with a hand-written gradient.
pub fn lstm_hidden(act: &Tensor, c: &Tensor) -> Result<Tensor> {
    act.contiguous()?.apply_op2(&c.contiguous()?, Hidden)
}

/// σ(x) = 1 / (1 + e^(−x)) for every element of `v`, in place.
#[inline(always)]
pub(crate) fn sigmoid_in_place(v: &mut [f32]) {
    for x in v {
        *x = 1.0 / (1.0 + super::fastmath::exp(-*x));
    }
}

/// tanh(x) = 1 − 2 / (1 + e^(2x)) for every element of `v`, in place (absolute error about
/// 1e-7 near 0, exact ±1 in the tails).
#[inline(always)]
pub(crate) fn tanh_in_place(v: &mut [f32]) {
    for x in v {
        *x = 1.0 - 2.0 / (1.0 + super::fastmath::exp(2.0 * *x));
    }
}

/// One row of LSTM gates, in place: `row` (`[4H]` pre-activations, gates i, f, g, o) plus
/// `bias`, then σ(i), σ(f), tanh(g), σ(o).
#[inline(always)]
pub(crate) fn activate_gates(row: &mut [f32], bias: &[f32]) {
    let hd = row.len() / 4;
    row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    let (input_forget, rest) = row.split_at_mut(2 * hd);
    let (g, o) = rest.split_at_mut(hd);
    sigmoid_in_place(input_forget);
    tanh_in_place(g);
    sigmoid_in_place(o);
}

/// One row's LSTM state update from activated gates `act` (`[4H]`): `c` (the old cell
/// state; zeros for the zero state) becomes c' = f·c + i·g, and `h` becomes o·tanh(c')
/// (`tanh_c`: H values of scratch).
#[inline(always)]
pub(crate) fn update_cell(act: &[f32], c: &mut [f32], h: &mut [f32], tanh_c: &mut [f32]) {
    let hd = c.len();
    for k in 0..hd {
        c[k] = act[hd + k] * c[k] + act[k] * act[2 * hd + k];
    }
    tanh_c.copy_from_slice(c);
    tanh_in_place(tanh_c);
    for k in 0..hd {
        h[k] = tanh_c[k] * act[3 * hd + k];
    }
}

/// The f32 values of a contiguous CPU storage.
pub(crate) fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 tensors only") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: contiguous tensors only"),
    }
}

/// Gates `[B, 4H]` checked against a state `[B, H]` or a bias `[4H]`: (B, H).
fn gate_dims(gates: &Layout, other: &Layout, op: &str) -> Result<(usize, usize)> {
    match (gates.dims(), other.dims()) {
        (&[b, g], &[b2, hd]) if b == b2 && g == 4 * hd => Ok((b, hd)),
        (&[b, g], &[g2]) if g == g2 && g % 4 == 0 => Ok((b, g / 4)),
        (g, c) => candle_core::bail!("{op}: gates {g:?} and {c:?} do not fit"),
    }
}

/// Runs `f` on the f32 values of `tensors` (made contiguous), for gradients on the CPU.
pub(super) fn with_f32<const N: usize, R>(tensors: [&Tensor; N], f: impl FnOnce([&[f32]; N]) -> R) -> Result<R> {
    let tensors: Vec<Tensor> = tensors.iter().map(|t| t.contiguous()).collect::<Result<_>>()?;
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: Vec<&[f32]> = Vec::with_capacity(N);
    for (storage, layout) in &guards {
        let Storage::Cpu(cpu) = &**storage else { candle_core::bail!("fused operations run on the CPU only") };
        slices.push(cpu_f32(cpu, layout, "fused operation")?);
    }
    let slices: [&[f32]; N] = slices.try_into().expect("N slices");
    Ok(f(slices))
}

/// The operation behind [`lstm_activations`].
struct Activations;

impl CustomOp2 for Activations {
    fn name(&self) -> &'static str {
        "lstm-activations"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (pre, bias) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = vec![0f32; b * 4 * hd];
        for (row, orow) in pre.chunks_exact(4 * hd).zip(out.chunks_exact_mut(4 * hd)) {
            orow.copy_from_slice(row);
            activate_gates(orow, bias);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, 4 * hd))))
    }

    fn bwd(
        &self,
        pre: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, g4) = pre.dims2()?;
        let hd = g4 / 4;
        let (dpre, dbias) = with_f32([res, grad], |[act, d]| {
            let mut dpre = Vec::with_capacity(b * g4);
            let mut dbias = vec![0f32; g4];
            for (arow, drow) in act.chunks_exact(g4).zip(d.chunks_exact(g4)) {
                for (k, (&a, &dk)) in arow.iter().zip(drow).enumerate() {
                    let v = if (2 * hd..3 * hd).contains(&k) { dk * (1.0 - a * a) } else { dk * a * (1.0 - a) };
                    dpre.push(v);
                    dbias[k] += v;
                }
            }
            (dpre, dbias)
        })?;
        Ok((Some(Tensor::from_vec(dpre, (b, g4), pre.device())?), Some(Tensor::from_vec(dbias, g4, bias.device())?)))
    }
}

/// The operation behind [`lstm_cell_state`].
struct CellState;

impl CustomOp2 for CellState {
    fn name(&self) -> &'static str {
        "lstm-cell-state"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (act, c) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = Vec::with_capacity(b * hd);
        for (a, cr) in act.chunks_exact(4 * hd).zip(c.chunks_exact(hd)) {
            for k in 0..hd {
                out.push(a[hd + k] * cr[k] + a[k] * a[2 * hd + k]);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, hd))))
    }

    fn bwd(&self, act: &Tensor, c: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, hd) = c.dims2()?;
        let (dact, dc) = with_f32([act, c, grad], |[act, c, dcn]| {
            let mut dact = vec![0f32; b * 4 * hd];
            let mut dc = Vec::with_capacity(b * hd);
            for r in 0..b {
                let a = &act[r * 4 * hd..(r + 1) * 4 * hd];
                let da = &mut dact[r * 4 * hd..(r + 1) * 4 * hd];
                for k in 0..hd {
                    let d = dcn[r * hd + k];
                    da[k] = d * a[2 * hd + k];
                    da[hd + k] = d * c[r * hd + k];
                    da[2 * hd + k] = d * a[k];
                    dc.push(d * a[hd + k]);
                }
            }
            (dact, dc)
        })?;
        Ok((Some(Tensor::from_vec(dact, (b, 4 * hd), act.device())?), Some(Tensor::from_vec(dc, (b, hd), c.device())?)))
    }
}

/// The operation behind [`lstm_hidden`].
struct Hidden;

impl CustomOp2 for Hidden {
    fn name(&self) -> &'static str {
        "lstm-hidden"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (act, c) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = c.to_vec();
        tanh_in_place(&mut out);
        for (a, orow) in act.chunks_exact(4 * hd).zip(out.chunks_exact_mut(hd)) {
            for (o, &og) in orow.iter_mut().zip(&a[3 * hd..]) {
                *o *= og;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, hd))))
    }

    fn bwd(&self, act: &Tensor, c: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, hd) = c.dims2()?;
        let (dact, dc) = with_f32([act, c, grad], |[act, c, dh]| {
            let mut t = c.to_vec();
            tanh_in_place(&mut t);
            let mut dact = vec![0f32; b * 4 * hd];
            let mut dc = vec![0f32; b * hd];
            for r in 0..b {
                let o = &act[r * 4 * hd + 3 * hd..(r + 1) * 4 * hd];
                let do_ = &mut dact[r * 4 * hd + 3 * hd..(r + 1) * 4 * hd];
                let rows = r * hd..(r + 1) * hd;
                for k in 0..hd {
                    let (tk, d) = (t[rows.start + k], dh[rows.start + k]);
                    do_[k] = d * tk;
                    dc[rows.start + k] = d * o[k] * (1.0 - tk * tk);
                }
            }
            (dact, dc)
        })?;
        Ok((Some(Tensor::from_vec(dact, (b, 4 * hd), act.device())?), Some(Tensor::from_vec(dc, (b, hd), c.device())?)))
    }
}

/// A one-shot output head for models that predict the whole horizon at once:
/// Linear(in → h·frame) → tanh → `[B, h, frame]`. Its linear layer is named `fc1`.
pub struct HorizonHead {
    fc: Linear,
    horizon: usize,
    frame: usize,
}

impl HorizonHead {
    /// Registers `fc1` for `in_dim` inputs and `horizon` frames of `frame` values.
    pub fn new(p: &mut ParamStore, in_dim: usize, horizon: usize, frame: usize) -> Result<Self> {
        Ok(HorizonHead { fc: Linear::new(p, "fc1", in_dim, horizon * frame)?, horizon, frame })
    }

    /// Maps `x` (`[B, in]`) to the predictions `[B, h, frame]`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let b = x.dims()[0];
        self.fc.bind(mode)?.forward(x)?.tanh()?.reshape((b, self.horizon, self.frame))
    }
}

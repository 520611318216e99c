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
//! repeat (transposed contiguous weights, the two LSTM biases summed).

use super::{Mode, ModelConfig};
use candle_core::{Device, Result, Tensor, Var};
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
        let var = Var::from_vec(values, shape, &self.device)?;
        let mut data = self.varmap.data().lock().expect("varmap lock");
        if data.contains_key(name) {
            candle_core::bail!("parameter {name} registered twice");
        }
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        self.count += n;
        Ok(tensor)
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
        let bound = 1.0 / (in_dim as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[out_dim, in_dim], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[out_dim], bound)?;
        Ok(Linear { weight, bias })
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLinear> {
        Ok(BoundLinear {
            weight_t: weight_for(&self.weight, mode).t()?.contiguous()?,
            bias: weight_for(&self.bias, mode),
        })
    }
}

/// A [`Linear`] bound for one forward pass: weight transposed to `[in, out]`, contiguous.
pub struct BoundLinear {
    weight_t: Tensor,
    bias: Tensor,
}

impl BoundLinear {
    /// Applies the layer to `x`: `[B, in]` → `[B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.weight_t)?.broadcast_add(&self.bias)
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
        let bound = 1.0 / (hidden as f64).sqrt();
        Ok(Lstm {
            weight_ih: p.uniform(&format!("{name}.weight_ih_l0"), &[4 * hidden, in_dim], bound)?,
            weight_hh: p.uniform(&format!("{name}.weight_hh_l0"), &[4 * hidden, hidden], bound)?,
            bias_ih: p.uniform(&format!("{name}.bias_ih_l0"), &[4 * hidden], bound)?,
            bias_hh: p.uniform(&format!("{name}.bias_hh_l0"), &[4 * hidden], bound)?,
            hidden,
        })
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLstm> {
        let bias = (weight_for(&self.bias_ih, mode) + weight_for(&self.bias_hh, mode))?;
        Ok(BoundLstm {
            w_ih_t: weight_for(&self.weight_ih, mode).t()?.contiguous()?,
            w_hh_t: weight_for(&self.weight_hh, mode).t()?.contiguous()?,
            bias,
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

/// An [`Lstm`] bound for one forward pass: `[in, 4H]` and `[H, 4H]` weights, one summed bias.
pub struct BoundLstm {
    w_ih_t: Tensor,
    w_hh_t: Tensor,
    bias: Tensor,
    hidden: usize,
}

impl BoundLstm {
    /// One time step on `x` (`[B, in]`): returns the output h (`[B, H]`) and the new state.
    pub fn step(&self, x: &Tensor, state: &LstmState) -> Result<(Tensor, LstmState)> {
        let hd = self.hidden;
        let mut gates = x.matmul(&self.w_ih_t)?;
        if let Some((h, _)) = &state.0 {
            gates = (gates + h.matmul(&self.w_hh_t)?)?;
        }
        let gates = gates.broadcast_add(&self.bias)?;
        let input_forget = candle_nn::ops::sigmoid(&gates.narrow(1, 0, 2 * hd)?)?;
        let i = input_forget.narrow(1, 0, hd)?;
        let g = gates.narrow(1, 2 * hd, hd)?.tanh()?;
        let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
        let c = match &state.0 {
            Some((_, c)) => ((input_forget.narrow(1, hd, hd)? * c)? + (i * g)?)?,
            None => (i * g)?,
        };
        let h = (o * c.tanh()?)?;
        Ok((h.clone(), LstmState(Some((h, c)))))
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

//! A model's parameters, drawn from a seeded generator, and how layers initialise them.
//!
//! candle's CPU generator cannot be seeded, so every weight is drawn here from a
//! [`ChaCha8Rng`] seeded by the model's seed, with PyTorch's default initialisation, and
//! registered as a [`Var`] in a [`VarMap`] under PyTorch's parameter name (`fc1.weight`,
//! `lstm1.weight_ih_l0`, ...), so a `state_dict` of the study's PyTorch models maps onto it
//! name for name.

use crate::common::random::standard_normal;
use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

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

    /// Renames the registered variable `from` to `to` (a checkpoint layout whose names are
    /// not PyTorch's, such as Chainer's `W` and `b`).
    pub fn rename(&mut self, from: &str, to: &str) -> Result<()> {
        let mut data = self.varmap.data().lock().expect("varmap lock");
        if data.contains_key(to) {
            candle_core::bail!("rename {from}: parameter {to} registered twice");
        }
        let var = data.remove(from).ok_or_else(|| candle_core::Error::Msg(format!("rename: no parameter {from}")))?;
        data.insert(to.to_string(), var);
        Ok(())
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

//! A convolution's weights as its op reads them: the kernel matrix, and (built on first use,
//! once per forward pass) its Winograd transform.

use super::winograd::Transform;
use crate::ops::storage::{cpu_f32, values};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use std::sync::OnceLock;

/// The weights of one stride-1 "same" convolution in one forward pass: the kernel matrix
/// `[out, in·k·k + 1]` (row o: the PyTorch kernel `[in, k, k]` of output o flattened, then
/// its bias) and, when a call takes the Winograd path, the kernel matrix followed by the
/// transformed kernels `[s²][out][in]` (one matrix per position of the s×s tiles), computed
/// once however many steps use the layer (so once per optimiser step in training, with one
/// gradient back to the kernel matrix).
pub struct ConvWeights {
    wb: Tensor,
    k: usize,
    in_ch: usize,
    winograd: OnceLock<Tensor>,
}

impl ConvWeights {
    /// The weights of a PyTorch kernel `[out, in, k, k]` and bias `[out]`.
    pub fn new(weight: &Tensor, bias: &Tensor) -> Result<Self> {
        let (out, in_ch, k, _) = weight.dims4()?;
        let wb = Tensor::cat(&[weight.reshape((out, ()))?, bias.reshape((out, 1))?], 1)?;
        Ok(ConvWeights { wb, k, in_ch, winograd: OnceLock::new() })
    }

    /// The kernel matrix `[out, in·k·k + 1]`.
    pub fn matrix(&self) -> &Tensor {
        &self.wb
    }

    /// Kernel side.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Input channels.
    pub fn in_channels(&self) -> usize {
        self.in_ch
    }

    /// The kernel matrix and its transform by `t`, one vector (built on the first call).
    pub(super) fn winograd(&self, t: &'static Transform) -> Result<&Tensor> {
        if let Some(w) = self.winograd.get() {
            return Ok(w);
        }
        let packed = self.wb.contiguous()?.apply_op1(Transformed { t, in_ch: self.in_ch })?;
        Ok(self.winograd.get_or_init(|| packed))
    }
}

/// The op behind [`ConvWeights::winograd`]: `[out, K + 1]` → `[out·(K + 1) + s²·out·in]`,
/// the matrix's values then `U = G g Gᵀ` of every kernel; its gradient adds `Gᵀ dU G` to the
/// kernel's.
struct Transformed {
    t: &'static Transform,
    in_ch: usize,
}

impl CustomOp1 for Transformed {
    fn name(&self) -> &'static str {
        "winograd-kernels"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let wb = cpu_f32(s, l, "winograd-kernels")?;
        let (cout, rs) = l.shape().dims2()?;
        let mut out = Vec::with_capacity(wb.len() + self.t.positions() * cout * self.in_ch);
        out.extend_from_slice(wb);
        out.resize(wb.len() + self.t.positions() * cout * self.in_ch, 0.0);
        self.t.kernels(wb, rs, cout, self.in_ch, &mut out[wb.len()..]);
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (cout, rs) = arg.dims2()?;
        values!(g = grad, "winograd-kernels");
        let (dwb, du) = g.split_at(cout * rs);
        let mut dwb = dwb.to_vec();
        self.t.kernels_adjoint(du, cout, self.in_ch, &mut dwb, rs);
        Ok(Some(Tensor::from_vec(dwb, (cout, rs), arg.device())?))
    }
}

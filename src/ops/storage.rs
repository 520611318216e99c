//! Borrowing a tensor's f32 values on the CPU: the one way every operation of this floor
//! reads its inputs.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

/// The f32 values of a contiguous CPU storage.
pub fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{op}: f32 tensors only") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: contiguous tensors only"),
    }
}

/// Runs `f` on the f32 values of `tensors` (made contiguous), for gradients on the CPU.
pub fn with_f32<const N: usize, R>(tensors: [&Tensor; N], f: impl FnOnce([&[f32]; N]) -> R) -> Result<R> {
    let tensors: Vec<Tensor> = tensors.iter().map(|t| t.contiguous()).collect::<Result<_>>()?;
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: Vec<&[f32]> = Vec::with_capacity(N);
    for (storage, layout) in &guards {
        slices.push(storage_f32(storage, layout, "fused operation")?);
    }
    let slices: [&[f32]; N] = slices.try_into().expect("N slices");
    Ok(f(slices))
}

/// The f32 values of a contiguous storage on the CPU (see [`cpu_f32`]); other devices are an
/// error naming `op`.
pub fn storage_f32<'a>(s: &'a Storage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(cpu) => cpu_f32(cpu, l, op),
        _ => candle_core::bail!("{op}: runs on the CPU only"),
    }
}

/// Borrows the values of `$t` (made contiguous first) as `$name: &[f32]`, for the operation
/// named `$op`.
macro_rules! values {
    ($name:ident = $t:expr, $op:expr) => {
        let owned = $t.contiguous()?;
        let (guard, layout) = owned.storage_and_layout();
        let $name = $crate::ops::storage::storage_f32(&guard, layout, $op)?;
    };
}
pub(crate) use values;

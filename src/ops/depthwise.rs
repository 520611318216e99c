//! Depthwise kernel application: every image of a batch convolved with its own kernels (CDNA's
//! transformations, Finn et al. 2016, TensorFlow's `depthwise_conv2d` with the batch as the
//! channel dimension).
//!
//! Built from differentiable candle ops, so gradients reach both the image and the kernels:
//! the zero-padded image is cut into its k·k shifted views (`narrow`), stacked as a
//! `[B, k·k, C·H·W]` patch tensor, and one batched matrix product with the kernels
//! `[B, N, k·k]` gives the `N` transformed images. The product is small (k·k = 9 or 25 rows),
//! so no custom backward is needed.

use candle_core::{Result, Tensor};

/// Applies each image's `N` kernels to all its channels: `image` `[B, C, H, W]`, `kernels`
/// `[B, N, k, k]` (k odd) → `[B, N, C, H, W]` with
/// `out[b, n, c, y, x] = Σ_{i, j} kernels[b, n, i, j] · image[b, c, y + i − k/2, x + j − k/2]`
/// (cross-correlation, "same" zero padding, as `tf.nn.depthwise_conv2d(..., 'SAME')`).
pub fn apply_kernels(image: &Tensor, kernels: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = image.dims4()?;
    let (kb, n, k, k2) = kernels.dims4()?;
    if kb != b || k != k2 || k % 2 == 0 {
        candle_core::bail!(
            "apply_kernels: kernels {:?} for images {:?} (expected [B, N, k, k] with the images' B and k odd)",
            kernels.dims(),
            image.dims()
        );
    }
    let r = k / 2;
    let padded = image.pad_with_zeros(2, r, r)?.pad_with_zeros(3, r, r)?;
    let mut views = Vec::with_capacity(k * k);
    for i in 0..k {
        let rows = padded.narrow(2, i, h)?;
        for j in 0..k {
            views.push(rows.narrow(3, j, w)?.reshape((b, 1, c * h * w))?);
        }
    }
    let patches = Tensor::cat(&views, 1)?; // [B, k·k, C·H·W]
    let out = kernels.reshape((b, n, k * k))?.contiguous()?.matmul(&patches)?; // [B, N, C·H·W]
    out.reshape((b, n, c, h, w))
}

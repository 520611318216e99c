//! Stride-1 "same" convolutions and ConvLSTM steps, the image models' main work (ACTVP, the
//! PMN family and CDNA, STUDY §4).
//!
//! candle's CPU convolution is slow, its backward pass (a direct `conv_transpose2d` for the
//! input gradient) far more so, and a 19-step recurrent rollout through candle's autograd
//! also pays for every concatenation, split and elementwise gate op. So these run as custom
//! ops with their own backward passes:
//!
//! - A convolution (stride 1, "same" zero padding, bias) is im2col + one matrix multiply per
//!   image (the `gemm` crate candle itself uses, built with AVX-512); planes of fewer than
//!   64 pixels are put together, several consecutive images to one patch matrix, so that
//!   the products keep their width (a 2×2 plane alone makes a 4-column product, and its
//!   weight gradient a product of depth 4 into a fresh matrix per image). Kernels of more
//!   than 2^18 values (CDNA's wider ConvLSTMs) get products of 256 columns on planes of 64
//!   pixels or more: taller row chunks, or blocks of images on 8×8. Its input is a list of
//!   channel groups ([`Channels`]) read in place, so concatenations are never materialised;
//!   constant planes (the tiled [state, action]) need no patch matrix at all, since their
//!   response depends only on which kernel taps fall inside the image. The backward pass is
//!   the same kernel: input gradient = convolution of the output gradient with the flipped,
//!   transposed kernel; weight gradient = `dY · im2col(x)ᵀ` per image or block, summed over
//!   the blocks in order. Patch matrices of one image are built a few image rows at a time,
//!   so that they stay in cache, and rebuilt in the backward pass rather than kept.
//! - A ConvLSTM step ([`conv_lstm_step`]) is one op: the convolution over (inputs, h)
//!   followed by the gate update, whose pre-activations it keeps for the backward pass. Its
//!   state (h, c) is one `[B, 2·hidden, H, W]` tensor that the next step, and other layers
//!   through [`Channels::Hidden`], read in place.
//! - ReLU can be fused into a convolution ([`conv2d`] with `relu`).
//! - 3×3 and 5×5 layers take Winograd's F(4×4, 3×3) / F(2×2, 5×5) / F(4×4, 5×5) instead of
//!   im2col where it measured faster for the layer's shape ([`winograd`]): the same op, its
//!   patch products replaced by 36 or 64 products of transformed tiles per block, forward and
//!   backward; the kernels are transformed once per binding of the layer's weights
//!   ([`ConvWeights`]).
//!
//! Kernels use PyTorch's layout `[out, in, k, k]`, packed with the bias into one kernel matrix
//! `[out, in·k·k + 1]` ([`ConvWeights`]). Work is split over the images (or blocks of images)
//! of a batch with rayon (`RAYON_NUM_THREADS` threads), each block's matrix multiplies on one
//! thread (gemm's own threading measured slower for these small products, so a batch of one
//! image uses one thread), unless the whole batch is one block of several images. The blocks
//! follow from the layer's sizes and every reduction over images runs in image order, so
//! results do not depend on the thread count.
//!
//! The kernels take f32 on the CPU. On any other device (or with the composed path forced,
//! [`super::path`]) every layer here runs as a composition of candle's own operations
//! (`composed.rs`), which gives the same function and gradients.

mod channels;
mod composed;
mod kernels;
mod op;
mod weights;
pub mod winograd;

pub use channels::{Channels, ConvLstmState};
pub use op::{conv2d, conv2d_same, conv_lstm_step};
pub use weights::ConvWeights;

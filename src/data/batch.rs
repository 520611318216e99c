//! What a model sees: a batch of windows in its representation (taxels or tactile images).

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// How a model sees a tactile frame.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Representation {
    /// The 48 taxel values (x1..x16, y1..y16, z1..z16): tensors `[B, T, 48]`.
    Taxels,
    /// The 4×4×3 grid upsampled bicubically to `size`×`size`: tensors `[B, T, 3, S, S]`.
    Image {
        /// Side of the square image.
        size: usize,
    },
}

impl Representation {
    /// Short label for tables: `taxels` or `image 32`.
    pub fn label(&self) -> String {
        match self {
            Representation::Taxels => "taxels".into(),
            Representation::Image { size } => format!("image {size}"),
        }
    }
}

/// A batch of windows in a model's representation.
#[derive(Debug, Clone)]
pub struct Batch {
    /// All `context + horizon` frames: `[B, T, 48]` or `[B, T, 3, S, S]`.
    pub frames: Tensor,
    /// All `context + horizon` poses, normalised: `[B, T, P]`.
    pub poses: Tensor,
    /// Context frames c.
    pub context: usize,
    /// Predicted frames h.
    pub horizon: usize,
}

impl Batch {
    /// Checks that `batch` can be rolled out: at least one context and one horizon frame, and
    /// c + h poses per window. A model's own rollout operation checks the same.
    pub fn check_rollout(&self) -> Result<()> {
        let (c, h) = (self.context, self.horizon);
        if c == 0 || h == 0 {
            candle_core::bail!("rollout needs at least one context and one horizon frame (c = {c}, h = {h})");
        }
        let pose_frames = self.poses.dims()[1];
        if pose_frames < c + h {
            candle_core::bail!("rollout needs {} poses per window, the batch has {pose_frames}", c + h);
        }
        Ok(())
    }

    /// Windows in the batch.
    pub fn len(&self) -> usize {
        self.frames.dims()[0]
    }

    /// Whether the batch holds no window.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The context frames: `[B, c, ...]`.
    pub fn context_frames(&self) -> Result<Tensor> {
        self.frames.narrow(1, 0, self.context)
    }

    /// The frames to be predicted: `[B, h, ...]`.
    pub fn target(&self) -> Result<Tensor> {
        self.frames.narrow(1, self.context, self.horizon)
    }
}

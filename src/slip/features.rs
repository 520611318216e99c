//! Forest inputs per tactile frame: the 48 scaled taxels, optionally with their change from
//! the previous frame.

use crate::spec::SlipFeatures;
use ndarray::Array2;

/// Values per tactile frame.
pub const FRAME_DIM: usize = 48;

/// The forest's inputs per frame ([`SlipFeatures`] is chosen in the spec).
impl SlipFeatures {
    /// Values per sample.
    pub fn dim(self) -> usize {
        match self {
            SlipFeatures::FrameAndDelta => 2 * FRAME_DIM,
            SlipFeatures::Frame => FRAME_DIM,
        }
    }
}

/// Appends the features of `frame` to `out`; `previous` is the frame before it (`None` for
/// a trial's first frame, whose delta is zero).
///
/// # Panics
/// When a frame does not have 48 values.
pub fn push_features<T: Copy + Into<f64>>(frame: &[T], previous: Option<&[T]>, kind: SlipFeatures, out: &mut Vec<f64>) {
    assert_eq!(frame.len(), FRAME_DIM, "slip features: a frame has {FRAME_DIM} values");
    out.extend(frame.iter().map(|&v| v.into()));
    if kind == SlipFeatures::FrameAndDelta {
        match previous {
            Some(p) => {
                assert_eq!(p.len(), FRAME_DIM, "slip features: a frame has {FRAME_DIM} values");
                out.extend(frame.iter().zip(p).map(|(&v, &w)| v.into() - w.into()));
            }
            None => out.extend(std::iter::repeat_n(0.0, FRAME_DIM)),
        }
    }
}

/// Features of every frame of one trial, `frames` row-major `n × 48` in time order.
///
/// # Panics
/// When `frames.len()` is not a multiple of 48.
pub fn frame_features<T: Copy + Into<f64>>(frames: &[T], kind: SlipFeatures) -> Array2<f64> {
    assert_eq!(frames.len() % FRAME_DIM, 0, "slip features: frames are rows of {FRAME_DIM}");
    let n = frames.len() / FRAME_DIM;
    let mut out = Vec::with_capacity(n * kind.dim());
    for (i, frame) in frames.chunks_exact(FRAME_DIM).enumerate() {
        let previous = (i > 0).then(|| &frames[(i - 1) * FRAME_DIM..i * FRAME_DIM]);
        push_features(frame, previous, kind, &mut out);
    }
    Array2::from_shape_vec((n, kind.dim()), out).expect("n × dim values")
}

//! Windowing (STUDY §2.5) and batching: `context + horizon` consecutive frames of one
//! trial, never crossing a trial boundary, turned into model tensors.

use super::{Batch, Representation};
use crate::data::image::{Bicubic, CHANNELS};
use crate::data::{ScaledTrial, WindowRef, TACTILE_DIM};
use crate::spec::WindowStarts;
use candle_core::{Device, Result, Tensor};

/// The window starts of a trial of `frames` frames, in increasing order.
///
/// [`WindowStarts::All`]: 0, stride, 2·stride, … up to `frames − (c+h)` inclusive.
/// [`WindowStarts::Study`]: the same but stopping at `frames − (c+h) − 1` (the study's code).
/// Empty when the trial is too short.
///
/// # Panics
/// If `stride` is zero.
pub fn window_starts(frames: usize, context: usize, horizon: usize, stride: usize, starts: WindowStarts) -> Vec<usize> {
    assert!(stride > 0, "window stride must be positive");
    let span = context + horizon;
    let slack = match starts {
        WindowStarts::All => 0,
        WindowStarts::Study => 1,
    };
    match frames.checked_sub(span + slack) {
        Some(last) => (0..=last).step_by(stride).collect(),
        None => Vec::new(),
    }
}

/// Every window of `trials`, in trial order then start order.
pub fn windows(
    trials: &[ScaledTrial],
    context: usize,
    horizon: usize,
    stride: usize,
    starts: WindowStarts,
) -> Vec<WindowRef> {
    trials
        .iter()
        .enumerate()
        .flat_map(|(trial, t)| {
            window_starts(t.len(), context, horizon, stride, starts)
                .into_iter()
                .map(move |start| WindowRef { trial, start })
        })
        .collect()
}

/// The tensors of the windows `refs` of `trials`: `frames` `[B, c+h, 48]` (taxels) or
/// `[B, c+h, 3, S, S]` (images, upsampled with [`crate::data::image`]) and `poses`
/// `[B, c+h, pose_dim]`, all f32.
///
/// Fails if a window runs past its trial or names a missing trial, or if trials disagree on
/// the pose size.
pub fn build_batch(
    trials: &[ScaledTrial],
    refs: &[WindowRef],
    context: usize,
    horizon: usize,
    repr: Representation,
    device: &Device,
) -> Result<Batch> {
    let span = context + horizon;
    let pose_dim = check_refs(trials, refs, span)?;
    let frame_len = match repr {
        Representation::Taxels => TACTILE_DIM,
        Representation::Image { size } => CHANNELS * size * size,
    };
    let mut frames = vec![0.0f32; refs.len() * span * frame_len];
    let mut poses = Vec::with_capacity(refs.len() * span * pose_dim);
    let mut out = frames.chunks_exact_mut(span * frame_len);
    for (r, dst) in refs.iter().zip(&mut out) {
        let t = &trials[r.trial];
        let taxels = &t.tactile[r.start * TACTILE_DIM..(r.start + span) * TACTILE_DIM];
        fill_frames(taxels, repr, dst);
        poses.extend_from_slice(&t.pose[r.start * pose_dim..(r.start + span) * pose_dim]);
    }
    let b = refs.len();
    let frames = match repr {
        Representation::Taxels => Tensor::from_vec(frames, (b, span, TACTILE_DIM), device)?,
        Representation::Image { size } => Tensor::from_vec(frames, (b, span, CHANNELS, size, size), device)?,
    };
    let poses = Tensor::from_vec(poses, (b, span, pose_dim), device)?;
    Ok(Batch { frames, poses, context, horizon })
}

/// Checks every window fits its trial; returns the common pose size (that of the first
/// trial when there is no window, 0 when there is no trial either).
fn check_refs(trials: &[ScaledTrial], refs: &[WindowRef], span: usize) -> Result<usize> {
    let mut pose_dim = None;
    for r in refs {
        let t = trials
            .get(r.trial)
            .ok_or_else(|| candle_core::Error::Msg(format!("window {r:?}: only {} trials", trials.len())))?;
        if r.start + span > t.len() {
            return Err(candle_core::Error::Msg(format!(
                "window {r:?} of {span} frames does not fit trial of {} frames",
                t.len()
            )));
        }
        if t.pose.len() != t.len() * t.pose_dim {
            return Err(candle_core::Error::Msg(format!(
                "trial {}: {} pose values for {} frames of {} values",
                r.trial,
                t.pose.len(),
                t.len(),
                t.pose_dim
            )));
        }
        match pose_dim {
            Some(p) if p != t.pose_dim => {
                return Err(candle_core::Error::Msg(format!("trials disagree on pose size: {p} and {}", t.pose_dim)))
            }
            _ => pose_dim = Some(t.pose_dim),
        }
    }
    Ok(pose_dim.or(trials.first().map(|t| t.pose_dim)).unwrap_or(0))
}

/// Writes one window's frames into `dst` in the model's representation.
fn fill_frames(taxels: &[f32], repr: Representation, dst: &mut [f32]) {
    match repr {
        Representation::Taxels => dst.copy_from_slice(taxels),
        Representation::Image { size } => {
            let bicubic = Bicubic::cached(size);
            let frame_len = CHANNELS * size * size;
            for (src, out) in taxels.chunks_exact(TACTILE_DIM).zip(dst.chunks_exact_mut(frame_len)) {
                bicubic.upsample(src, out);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::image::taxels_to_image;

    /// A trial whose tactile value encodes (trial, frame, channel) and pose (trial, frame, k).
    fn trial(id: usize, frames: usize, pose_dim: usize) -> ScaledTrial {
        let tactile = (0..frames * TACTILE_DIM)
            .map(|i| (id * 100_000 + (i / TACTILE_DIM) * 100 + i % TACTILE_DIM) as f32)
            .collect();
        let pose =
            (0..frames * pose_dim).map(|i| -((id * 100_000 + (i / pose_dim) * 100 + i % pose_dim) as f32)).collect();
        ScaledTrial { tactile, pose, pose_dim }
    }

    #[test]
    fn starts_all_and_study() {
        assert_eq!(window_starts(25, 10, 10, 1, WindowStarts::All), vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(window_starts(25, 10, 10, 1, WindowStarts::Study), vec![0, 1, 2, 3, 4]);
        assert_eq!(window_starts(25, 10, 10, 2, WindowStarts::All), vec![0, 2, 4]);
        assert_eq!(window_starts(25, 10, 10, 5, WindowStarts::All), vec![0, 5]);
        assert_eq!(window_starts(20, 10, 10, 1, WindowStarts::All), vec![0]);
        assert!(window_starts(20, 10, 10, 1, WindowStarts::Study).is_empty());
        assert!(window_starts(19, 10, 10, 1, WindowStarts::All).is_empty());
        assert!(window_starts(0, 10, 10, 3, WindowStarts::All).is_empty());
    }

    #[test]
    fn counts_match_the_per_trial_rule() {
        // N - 19 windows per trial of N frames (STUDY §2.5), N - 20 with the study's starts.
        let lens = [132usize, 20, 19, 3785, 200];
        let trials: Vec<_> = lens.iter().enumerate().map(|(i, &n)| trial(i, n, 6)).collect();
        let all: usize = lens.iter().map(|&n| n.saturating_sub(19)).sum();
        let study: usize = lens.iter().map(|&n| n.saturating_sub(20)).sum();
        assert_eq!(windows(&trials, 10, 10, 1, WindowStarts::All).len(), all);
        assert_eq!(windows(&trials, 10, 10, 1, WindowStarts::Study).len(), study);
    }

    #[test]
    fn windows_stay_inside_their_trial_in_order() {
        let trials = vec![trial(0, 30, 6), trial(1, 19, 6), trial(2, 24, 6)];
        let refs = windows(&trials, 10, 10, 3, WindowStarts::All);
        let want: Vec<_> = [(0, 0), (0, 3), (0, 6), (0, 9), (2, 0), (2, 3)]
            .iter()
            .map(|&(trial, start)| WindowRef { trial, start })
            .collect();
        assert_eq!(refs, want);
        for r in &refs {
            assert!(r.start + 20 <= trials[r.trial].len());
        }
    }

    #[test]
    fn taxel_batch_shapes_and_values() -> Result<()> {
        let trials = vec![trial(0, 30, 6), trial(1, 25, 6)];
        let refs = [WindowRef { trial: 1, start: 5 }, WindowRef { trial: 0, start: 0 }];
        let b = build_batch(&trials, &refs, 3, 2, Representation::Taxels, &Device::Cpu)?;
        assert_eq!(b.frames.dims(), &[2, 5, 48]);
        assert_eq!(b.poses.dims(), &[2, 5, 6]);
        assert_eq!((b.context, b.horizon), (3, 2));
        let f = b.frames.to_vec3::<f32>()?;
        let p = b.poses.to_vec3::<f32>()?;
        assert_eq!(f[0][0][0], 100_000.0 + 500.0);
        assert_eq!(f[0][4][47], 100_000.0 + 900.0 + 47.0);
        assert_eq!(f[1][2][7], 207.0);
        assert_eq!(p[0][1][5], -(100_000.0 + 600.0 + 5.0));
        assert_eq!(p[1][4][0], -400.0);
        Ok(())
    }

    #[test]
    fn image_batch_is_the_upsampled_frames() -> Result<()> {
        let mut t = trial(0, 22, 6);
        t.tactile.iter_mut().for_each(|v| *v = (*v % 97.0) / 97.0);
        let trials = vec![t];
        let refs = [WindowRef { trial: 0, start: 2 }];
        let repr = Representation::Image { size: 32 };
        let b = build_batch(&trials, &refs, 10, 10, repr, &Device::Cpu)?;
        assert_eq!(b.frames.dims(), &[1, 20, 3, 32, 32]);
        let got = b.frames.flatten_all()?.to_vec1::<f32>()?;
        let mut want = vec![0.0; 3 * 32 * 32];
        taxels_to_image(&trials[0].tactile[7 * 48..8 * 48], 32, &mut want);
        assert_eq!(&got[5 * 3072..6 * 3072], &want[..]);
        Ok(())
    }

    #[test]
    fn bad_windows_are_errors() {
        let trials = vec![trial(0, 25, 6)];
        let past_end = [WindowRef { trial: 0, start: 6 }];
        assert!(build_batch(&trials, &past_end, 10, 10, Representation::Taxels, &Device::Cpu).is_err());
        let no_trial = [WindowRef { trial: 1, start: 0 }];
        assert!(build_batch(&trials, &no_trial, 10, 10, Representation::Taxels, &Device::Cpu).is_err());
    }

    #[test]
    fn empty_batch_keeps_shapes() -> Result<()> {
        let trials = vec![trial(0, 25, 9)];
        let b = build_batch(&trials, &[], 10, 10, Representation::Taxels, &Device::Cpu)?;
        assert_eq!(b.frames.dims(), &[0, 20, 48]);
        assert_eq!(b.poses.dims(), &[0, 20, 9]);
        Ok(())
    }

    /// Windows per second of batch building (one thread), 256 windows of 10 + 10 frames.
    /// Run with `cargo test --release --lib build_batch_speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn build_batch_speed() -> Result<()> {
        let trials: Vec<_> = (0..4).map(|i| trial(i, 400, 6)).collect();
        let refs: Vec<_> = windows(&trials, 10, 10, 1, WindowStarts::All).into_iter().take(256).collect();
        for repr in [Representation::Taxels, Representation::Image { size: 32 }, Representation::Image { size: 64 }] {
            let reps = 20;
            let start = std::time::Instant::now();
            for _ in 0..reps {
                build_batch(&trials, &refs, 10, 10, repr, &Device::Cpu)?;
            }
            let per_s = (reps * refs.len()) as f64 / start.elapsed().as_secs_f64();
            println!("{}: {per_s:.0} windows/s", repr.label());
        }
        Ok(())
    }
}

//! The closed-loop rollout every recurrent model shares (STUDY §4).
//!
//! For i = 0 ..= c+h-2 the cell sees frame x_i (ground truth while i < c, its own previous
//! output afterwards), the "action" p_{i+1} (the pose at the frame being predicted) and the
//! "state" p_0 (the pose at the window's first frame); its output at step i predicts frame
//! i+1, and the outputs of steps c-1 ..= c+h-2 are the h predictions (the steps before
//! produce no prediction that is read: [`RecurrentCell::advance`]). The recurrent state
//! starts at zero in every window. Frames may have any shape (`[B, 48]`, `[B, 3, S, S]`).
//!
//! [`rollout_scheduled`] is the training-time variant with scheduled sampling (Bengio et al.
//! 2015; CDNA's training): at steps i ≥ c some windows see their ground-truth frame x_i
//! instead of their own prediction.

use crate::data::Batch;
use candle_core::{Result, Tensor};

/// One step of a recurrent model, as the rollout drives it.
pub trait RecurrentCell {
    /// The recurrent state carried from step to step.
    type State;

    /// The state at the start of every window, for `batch` windows.
    fn zero_state(&self, batch: usize) -> Result<Self::State>;

    /// One step: input frame `x` (`[B, ...]`), `action` p_{i+1} and `state_pose` p_0
    /// (`[B, P]`), state `s`; returns the predicted next frame (shaped like `x`) and the new
    /// state.
    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)>;

    /// A step whose prediction nobody reads (steps 0 ..= c-2: the next input is a
    /// ground-truth frame and the prediction is no output): the new state only. By default
    /// [`RecurrentCell::step`]'s, its prediction dropped; a cell whose output layers do not
    /// feed its state overrides it to skip them, which changes no value or gradient.
    fn advance(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<Self::State> {
        Ok(self.step(x, action, state_pose, s)?.1)
    }
}

/// Runs `cell` over every window of `batch` and stacks the h predictions: `[B, h, ...]`.
///
/// Reads only the context frames and the first c+h poses of `batch`, so it is safe in
/// evaluation (the horizon frames are never seen).
pub fn rollout<C: RecurrentCell>(cell: &C, batch: &Batch) -> Result<Tensor> {
    run(cell, batch, None)
}

/// [`rollout`] with scheduled sampling: `truth[j]` (`[B]`, values 0 or 1) says which windows
/// see their ground-truth frame x_{c+j} at step c+j (1) instead of their own prediction (0),
/// for j = 0 .. h-1 (h − 1 masks; step c+h-1 does not exist). Reads the horizon frames:
/// training only.
pub fn rollout_scheduled<C: RecurrentCell>(cell: &C, batch: &Batch, truth: &[Tensor]) -> Result<Tensor> {
    if truth.len() + 1 != batch.horizon {
        candle_core::bail!(
            "scheduled sampling needs h - 1 = {} masks, got {}",
            batch.horizon.saturating_sub(1),
            truth.len()
        );
    }
    run(cell, batch, Some(truth))
}

/// The rollout, with ground truth mixed into the inputs of steps ≥ c where `truth` says.
fn run<C: RecurrentCell>(cell: &C, batch: &Batch, truth: Option<&[Tensor]>) -> Result<Tensor> {
    batch.check_rollout()?;
    let (c, h) = (batch.context, batch.horizon);
    // Time-major copies so that every step takes a contiguous [B, ...] slice; the horizon
    // frames only when scheduled sampling reads them.
    let seen = if truth.is_some() { c + h - 1 } else { c };
    let frames = batch.frames.narrow(1, 0, seen)?.transpose(0, 1)?.contiguous()?;
    let poses = batch.poses.narrow(1, 0, c + h)?.transpose(0, 1)?.contiguous()?;
    let state_pose = poses.get(0)?;
    let mut state = cell.zero_state(batch.len())?;
    for i in 0..c - 1 {
        state = cell.advance(&frames.get(i)?, &poses.get(i + 1)?, &state_pose, state)?;
    }
    let mut outputs = Vec::with_capacity(h);
    let mut previous: Option<Tensor> = None;
    for i in c - 1..c + h - 1 {
        let x = match (previous.take(), truth) {
            (Some(y), None) if i >= c => y,
            (Some(y), Some(masks)) if i >= c => mix(&y, &frames.get(i)?, &masks[i - c])?,
            _ => frames.get(i)?,
        };
        let (y, next) = cell.step(&x, &poses.get(i + 1)?, &state_pose, state)?;
        state = next;
        outputs.push(y.clone());
        previous = Some(y);
    }
    Tensor::stack(&outputs, 1)
}

/// own·(1 − m) + truth·m per window, `m` `[B]` broadcast over the frame.
fn mix(own: &Tensor, truth: &Tensor, m: &Tensor) -> Result<Tensor> {
    let mut shape = vec![1; own.rank()];
    shape[0] = own.dims()[0];
    let m = m.to_dtype(own.dtype())?.reshape(shape)?;
    own.broadcast_mul(&(1.0 - &m)?)?.broadcast_add(&truth.broadcast_mul(&m)?)
}

/// Test support: a cell's [`RecurrentCell::advance`] against its default.
#[cfg(test)]
pub(crate) mod checks {
    use super::{rollout, RecurrentCell};
    use crate::data::Batch;
    use crate::nn::param::ParamStore;
    use candle_core::{Device, Result, Tensor};
    use candle_nn::VarMap;

    /// `cell` with the default [`RecurrentCell::advance`] (its full step, prediction dropped).
    struct StepOnly<'a, C>(&'a C);

    impl<C: RecurrentCell> RecurrentCell for StepOnly<'_, C> {
        type State = C::State;

        fn zero_state(&self, batch: usize) -> Result<C::State> {
            self.0.zero_state(batch)
        }

        fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: C::State) -> Result<(Tensor, C::State)> {
            self.0.step(x, action, state_pose, s)
        }
    }

    /// A batch of `b` windows of 3 + 2 frames of `frame` dims (values in [0, 1)) and poses of
    /// `pose_dim` values, from `seed`.
    pub(crate) fn batch(b: usize, frame: &[usize], pose_dim: usize, seed: u64) -> Batch {
        let mut p = ParamStore::new(seed, &Device::Cpu);
        let frames = (p.uniform("frames", &[&[b, 5], frame].concat(), 0.5).unwrap() + 0.5).unwrap();
        let poses = p.normal("poses", &[b, 5, pose_dim], 0.0, 1.0).unwrap();
        Batch { frames, poses, context: 3, horizon: 2 }
    }

    /// Asserts that the rollouts of `cell` and of `cell` with the default advance give the
    /// same predictions and (for a cell bound for training, with its model's `vars`) the
    /// same gradient of their sum for every variable, bit for bit.
    pub(crate) fn assert_advance_is_step<C: RecurrentCell>(cell: &C, batch: &Batch, vars: Option<&VarMap>) {
        let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let own = rollout(cell, batch).unwrap();
        let full = rollout(&StepOnly(cell), batch).unwrap();
        assert_eq!(values(&own), values(&full), "predictions");
        let Some(vars) = vars else { return };
        let (g_own, g_full) = (own.sum_all().unwrap().backward().unwrap(), full.sum_all().unwrap().backward().unwrap());
        let mut compared = 0;
        for (name, var) in vars.data().lock().unwrap().iter() {
            let (a, b) = (g_own.get(var.as_tensor()), g_full.get(var.as_tensor()));
            assert_eq!(a.map(values), b.map(values), "the gradient of {name}");
            compared += usize::from(a.is_some());
        }
        assert!(compared > 0, "no variable got a gradient");
    }
}

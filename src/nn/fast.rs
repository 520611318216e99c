//! A dedicated inference path for recurrent models: the same weights as the candle model,
//! copied once into plain f32 buffers, and one step of the model over many windows at once
//! on preallocated buffers (no tensor, no allocation per step).
//!
//! A model offers it through [`Model::fast_recurrent`](crate::models::Model::fast_recurrent)
//! (ACTP's is [`crate::ops::actp_rollout::ActpStep`], the step its training operation runs);
//! the streaming predictor ([`crate::stream`]) drives it with the rollout rules of
//! [`rollout`](super::rollout).

/// One step of a recurrent model on plain f32 buffers, for `n` windows at once.
///
/// Rows are windows: `x` and `out` are `[n, frame_len]`, `action` and `state_pose` are
/// `[n, pose_len]`, `state` is `[n, state_len]` and is updated in place. The all-zero state
/// buffer is the state at the start of every window. A step reads the inputs of row r only
/// to compute row r, so rows may be at any point of their own windows.
pub trait FastRecurrent: Send {
    /// Values per frame (48 for taxel models).
    fn frame_len(&self) -> usize;
    /// Values per pose.
    fn pose_len(&self) -> usize;
    /// Values of one window's recurrent state.
    fn state_len(&self) -> usize;
    /// Makes room for steps of up to `rows` windows, so that [`FastRecurrent::step`] does
    /// not allocate.
    fn reserve(&mut self, rows: usize);
    /// One step of `x.len() / frame_len` windows: input frame, action p_{i+1}, state pose p_0
    /// and state in; predicted next frame out, state updated.
    fn step(&mut self, x: &[f32], action: &[f32], state_pose: &[f32], state: &mut [f32], out: &mut [f32]);
}

//! The model side of the streaming predictor: from one preprocessed frame and pose at a time
//! (and the planned poses) to the h predicted frames, equal to batch evaluation of the window
//! that ends at the newest frame.
//!
//! Batch evaluation ([`crate::nn::rollout`]) starts the recurrent state at zero in every
//! window. [`Staggered`] keeps the windows that are still reading their context as a batch of
//! staggered states: when frame x_t arrives, every open window takes its step on x_{t-1}
//! (action p_t, now measured) in one batched step, a new zero-state window opens at t-1, and
//! the window whose context ends at t takes its last context step on x_t with the planned
//! p_{t+1} and rolls out h-1 further steps from a copy of its state. The kept states therefore
//! only ever saw measured poses; planned poses enter only the rollout copy. A frame costs one
//! batched step of c-1 windows plus h single steps. [`Windowed`] serves any model: it keeps
//! the last c frames and calls [`Model::forward`] on the window at batch 1.

use crate::data::image::image_to_taxels;
use crate::data::windows::build_batch;
use crate::data::{ScaledTrial, WindowRef, TACTILE_DIM};
use crate::models::{Mode, Model, Representation};
use crate::nn::fast::FastRecurrent;
use candle_core::Device;
use std::collections::VecDeque;
use std::sync::Arc;

/// A model served one frame at a time.
pub trait Engine: Send {
    /// Context frames c.
    fn context(&self) -> usize;
    /// Predicted frames h.
    fn horizon(&self) -> usize;
    /// Values per (normalised) pose.
    fn pose_len(&self) -> usize;
    /// Feeds the next normalised frame (48 values) and its pose, with the planned poses of
    /// the next h frames (`[h, P]`). Once c frames have been fed, writes the h predicted
    /// frames (`[h, 48]`, normalised) to `out` and returns true.
    fn push(&mut self, frame: &[f32], pose: &[f32], planned: &[f32], out: &mut [f32]) -> anyhow::Result<bool>;
    /// Forgets every frame (a new trial).
    fn reset(&mut self);
    /// Short name for reports: `fast` or `candle`.
    fn name(&self) -> &'static str;
}

/// The exact incremental engine over a model's [`FastRecurrent`] step (see the module docs).
pub struct Staggered {
    cell: Box<dyn FastRecurrent>,
    context: usize,
    horizon: usize,
    pose: usize,
    state_len: usize,
    /// c - 1 slots of open windows: window s lives in slot s mod (c-1).
    slots: usize,
    states: Vec<f32>,
    state_poses: Vec<f32>,
    /// Batched inputs and discarded outputs of the context step.
    xs: Vec<f32>,
    actions: Vec<f32>,
    outs: Vec<f32>,
    previous_frame: Vec<f32>,
    previous_pose: Vec<f32>,
    roll_state: Vec<f32>,
    roll_pose: Vec<f32>,
    roll_x: Vec<f32>,
    frames: usize,
}

impl Staggered {
    /// An engine for windows of `context` + `horizon` frames over `cell` (taxel frames).
    pub fn new(mut cell: Box<dyn FastRecurrent>, context: usize, horizon: usize) -> anyhow::Result<Self> {
        anyhow::ensure!(context > 0 && horizon > 0, "streaming needs c > 0 and h > 0 (c = {context}, h = {horizon})");
        anyhow::ensure!(
            cell.frame_len() == TACTILE_DIM,
            "the fast path of this model works on {} values per frame, not 48 taxels",
            cell.frame_len()
        );
        let (f, p, s) = (TACTILE_DIM, cell.pose_len(), cell.state_len());
        let slots = context - 1;
        cell.reserve(slots.max(1));
        Ok(Staggered {
            cell,
            context,
            horizon,
            pose: p,
            state_len: s,
            slots,
            states: vec![0.0; slots * s],
            state_poses: vec![0.0; slots * p],
            xs: vec![0.0; slots * f],
            actions: vec![0.0; slots * p],
            outs: vec![0.0; slots * f],
            previous_frame: vec![0.0; f],
            previous_pose: vec![0.0; p],
            roll_state: vec![0.0; s],
            roll_pose: vec![0.0; p],
            roll_x: vec![0.0; f],
            frames: 0,
        })
    }
}

impl Engine for Staggered {
    fn context(&self) -> usize {
        self.context
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn pose_len(&self) -> usize {
        self.pose
    }

    fn push(&mut self, frame: &[f32], pose: &[f32], planned: &[f32], out: &mut [f32]) -> anyhow::Result<bool> {
        let (f, p, s, h) = (TACTILE_DIM, self.pose, self.state_len, self.horizon);
        check_lengths(frame, pose, planned, out, p, h)?;
        let t = self.frames;
        if t >= 1 && self.slots > 0 {
            // Window t-1 opens (zero state); every open window reads x_{t-1} with action p_t.
            let open = (t - 1) % self.slots;
            self.states[open * s..(open + 1) * s].fill(0.0);
            self.state_poses[open * p..(open + 1) * p].copy_from_slice(&self.previous_pose);
            let active = t.min(self.slots);
            for r in 0..active {
                self.xs[r * f..(r + 1) * f].copy_from_slice(&self.previous_frame);
                self.actions[r * p..(r + 1) * p].copy_from_slice(pose);
            }
            self.cell.step(
                &self.xs[..active * f],
                &self.actions[..active * p],
                &self.state_poses[..active * p],
                &mut self.states[..active * s],
                &mut self.outs[..active * f],
            );
        }
        self.previous_frame.copy_from_slice(frame);
        self.previous_pose.copy_from_slice(pose);
        self.frames += 1;
        if t + 1 < self.context {
            return Ok(false);
        }
        // Window t+1-c has read x_{t+1-c} .. x_{t-1}: its last context step and the rollout.
        if self.slots > 0 {
            let slot = (t + 1 - self.context) % self.slots;
            self.roll_state.copy_from_slice(&self.states[slot * s..(slot + 1) * s]);
            self.roll_pose.copy_from_slice(&self.state_poses[slot * p..(slot + 1) * p]);
        } else {
            self.roll_state.fill(0.0);
            self.roll_pose.copy_from_slice(pose);
        }
        self.roll_x.copy_from_slice(frame);
        for k in 0..h {
            let y = &mut out[k * f..(k + 1) * f];
            self.cell.step(&self.roll_x, &planned[k * p..(k + 1) * p], &self.roll_pose, &mut self.roll_state, y);
            self.roll_x.copy_from_slice(y);
        }
        Ok(true)
    }

    fn reset(&mut self) {
        self.frames = 0;
    }

    fn name(&self) -> &'static str {
        "fast"
    }
}

/// Checks the buffers of one [`Engine::push`].
fn check_lengths(frame: &[f32], pose: &[f32], planned: &[f32], out: &[f32], p: usize, h: usize) -> anyhow::Result<()> {
    anyhow::ensure!(frame.len() == TACTILE_DIM, "streaming: a frame has {TACTILE_DIM} values, got {}", frame.len());
    anyhow::ensure!(pose.len() == p, "streaming: a pose has {p} values, got {}", pose.len());
    anyhow::ensure!(
        planned.len() == h * p,
        "streaming: {h} planned poses of {p} values expected, got {} values",
        planned.len()
    );
    anyhow::ensure!(
        out.len() == h * TACTILE_DIM,
        "streaming: the output holds {h} frames of {TACTILE_DIM}, got {} values",
        out.len()
    );
    Ok(())
}

/// Any model at batch 1: the window of the last c frames through [`Model::forward`].
pub struct Windowed {
    model: Arc<dyn Model>,
    context: usize,
    horizon: usize,
    pose: usize,
    frames: VecDeque<Vec<f32>>,
    poses: VecDeque<Vec<f32>>,
}

impl Windowed {
    /// An engine for `model` with windows of `context` + `horizon` frames and `pose`-value
    /// poses.
    pub fn new(model: Arc<dyn Model>, context: usize, horizon: usize, pose: usize) -> anyhow::Result<Self> {
        anyhow::ensure!(context > 0 && horizon > 0, "streaming needs c > 0 and h > 0 (c = {context}, h = {horizon})");
        Ok(Windowed { model, context, horizon, pose, frames: VecDeque::new(), poses: VecDeque::new() })
    }
}

impl Engine for Windowed {
    fn context(&self) -> usize {
        self.context
    }

    fn horizon(&self) -> usize {
        self.horizon
    }

    fn pose_len(&self) -> usize {
        self.pose
    }

    fn push(&mut self, frame: &[f32], pose: &[f32], planned: &[f32], out: &mut [f32]) -> anyhow::Result<bool> {
        let (c, h, p) = (self.context, self.horizon, self.pose);
        check_lengths(frame, pose, planned, out, p, h)?;
        self.frames.push_back(frame.to_vec());
        self.poses.push_back(pose.to_vec());
        if self.frames.len() > c {
            self.frames.pop_front();
            self.poses.pop_front();
        }
        if self.frames.len() < c {
            return Ok(false);
        }
        // The horizon frames are never read in evaluation: zeros.
        let mut tactile: Vec<f32> = self.frames.iter().flatten().copied().collect();
        tactile.resize((c + h) * TACTILE_DIM, 0.0);
        let mut poses: Vec<f32> = self.poses.iter().flatten().copied().collect();
        poses.extend_from_slice(planned);
        let trial = ScaledTrial { tactile, pose: poses, pose_dim: p };
        let repr = self.model.info().representation;
        let batch =
            build_batch(std::slice::from_ref(&trial), &[WindowRef { trial: 0, start: 0 }], c, h, repr, &Device::Cpu)?;
        let pred = self.model.forward(&batch, Mode::Eval)?.flatten_all()?.to_vec1::<f32>()?;
        match repr {
            Representation::Taxels => out.copy_from_slice(&pred),
            Representation::Image { size } => {
                let per = pred.len() / h;
                for (k, o) in out.chunks_exact_mut(TACTILE_DIM).enumerate() {
                    image_to_taxels(&pred[k * per..(k + 1) * per], size, o);
                }
            }
        }
        Ok(true)
    }

    fn reset(&mut self) {
        self.frames.clear();
        self.poses.clear();
    }

    fn name(&self) -> &'static str {
        "candle"
    }
}

//! Evaluation (STUDY §6): every window of a trial predicted, scored per horizon step on the
//! 48 taxels (all models) and on the model's own images (image models), then averaged over
//! the trial's windows. Aggregation over trials, objects and seeds happens in [`crate::report`].

pub mod metrics;
pub mod ssim;

use crate::data::image::{image_to_taxels, taxels_to_image};
use crate::data::windows::{build_batch, window_starts};
use crate::data::{ScaledTrial, WindowRef, TACTILE_DIM, TAXELS};
use crate::models::{Mode, Model, Representation};
use crate::record::{Role, StepScores};
use crate::spec::WindowStarts;
use candle_core::Device;
use metrics::PsnrConvention;
use ssim::{Ssim, SsimConvention};

/// Image side on which taxel-space SSIM is computed: both frames are upsampled bicubically
/// to this size (SSIM needs an image; 32 is the study's image size).
pub const TAXEL_SSIM_SIZE: usize = 32;

/// How a trial is evaluated.
#[derive(Debug, Clone)]
pub struct EvalSettings {
    /// Context frames c.
    pub context: usize,
    /// Predicted frames h.
    pub horizon: usize,
    /// Where windows start.
    pub starts: WindowStarts,
    /// Windows per forward pass.
    pub batch_size: usize,
    /// Step between the scored windows of train trials.
    pub train_stride: usize,
    /// Step between the scored windows of test trials.
    pub test_stride: usize,
    /// Whether SSIM is computed.
    pub ssim: bool,
    /// Device of the model.
    pub device: Device,
}

/// Per-step sums of every metric over the frames of one trial.
struct Accumulator {
    full: bool,
    ssim: Option<(Ssim, Ssim)>,
    abs: Vec<f64>,
    abs_axis: Vec<[f64; 3]>,
    psnr_study: Vec<f64>,
    psnr_standard: Vec<f64>,
    ssim_study: Vec<f64>,
    ssim_standard: Vec<f64>,
}

impl Accumulator {
    fn new(horizon: usize, full: bool, ssim: Option<(Ssim, Ssim)>) -> Self {
        Accumulator {
            full,
            ssim,
            abs: vec![0.0; horizon],
            abs_axis: vec![[0.0; 3]; horizon],
            psnr_study: vec![0.0; horizon],
            psnr_standard: vec![0.0; horizon],
            ssim_study: vec![0.0; horizon],
            ssim_standard: vec![0.0; horizon],
        }
    }

    /// Adds one predicted frame at horizon step `t`. `axes` splits MAE by force axis (taxel
    /// vectors only); `images` gives the frames on which SSIM is computed.
    fn add(&mut self, t: usize, pred: &[f32], gt: &[f32], axes: bool, images: Option<(&[f32], &[f32])>) {
        self.abs[t] += metrics::mae(pred, gt);
        if axes {
            for (a, sum) in self.abs_axis[t].iter_mut().enumerate() {
                let r = a * TAXELS..(a + 1) * TAXELS;
                *sum += metrics::mae(&pred[r.clone()], &gt[r]);
            }
        }
        if !self.full {
            return;
        }
        self.psnr_study[t] += metrics::psnr(pred, gt, PsnrConvention::Study);
        self.psnr_standard[t] += metrics::psnr(pred, gt, PsnrConvention::Standard);
        if let (Some((study, standard)), Some((p, g))) = (&self.ssim, images) {
            self.ssim_study[t] += study.frame(p, g);
            self.ssim_standard[t] += standard.frame(p, g);
        }
    }

    fn finish(self, windows: usize, axes: bool) -> StepScores {
        let n = windows.max(1) as f64;
        let mean = |v: Vec<f64>| v.into_iter().map(|s| s / n).collect::<Vec<_>>();
        let full = self.full;
        let with_ssim = full && self.ssim.is_some();
        StepScores {
            mae: mean(self.abs),
            mae_axis: if axes { self.abs_axis.into_iter().map(|a| a.map(|s| s / n)).collect() } else { Vec::new() },
            psnr_study: full.then(|| mean(self.psnr_study)),
            psnr_standard: full.then(|| mean(self.psnr_standard)),
            ssim_study: with_ssim.then(|| mean(self.ssim_study)),
            ssim_standard: with_ssim.then(|| mean(self.ssim_standard)),
        }
    }
}

fn ssim_pair(size: usize) -> (Ssim, Ssim) {
    (Ssim::new(SsimConvention::Study, size), Ssim::new(SsimConvention::Standard, size))
}

/// Scores of one trial: taxel-space scores for every model, image-space for image models,
/// and the predicted taxels themselves (for slip prediction and figures).
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// Windows scored.
    pub windows: usize,
    /// First frame of each window, in order.
    pub starts: Vec<usize>,
    /// Predicted taxels (normalised), `[windows, h, 48]` row-major; image models' predictions
    /// downsampled to 4×4.
    pub predictions: Vec<f32>,
    /// On the 48 taxels.
    pub taxels: StepScores,
    /// On the model's images.
    pub image: Option<StepScores>,
}

/// Predicts every window of trial `index` and scores it. Train trials (`role`) get MAE only;
/// test trials get every metric.
pub fn score_trial(
    model: &dyn Model,
    trials: &[ScaledTrial],
    index: usize,
    role: Role,
    s: &EvalSettings,
) -> anyhow::Result<Scored> {
    let trial = &trials[index];
    let (c, h) = (s.context, s.horizon);
    let refs: Vec<WindowRef> =
        window_starts(trial.len(), c, h, if role.is_test() { s.test_stride } else { s.train_stride }, s.starts).into_iter().map(|start| WindowRef { trial: index, start }).collect();
    let full = role.is_test();
    let repr = model.info().representation;
    let mut taxel_acc = Accumulator::new(h, full, (full && s.ssim).then(|| ssim_pair(TAXEL_SSIM_SIZE)));
    let mut image_acc = match repr {
        Representation::Image { size } => Some(Accumulator::new(h, full, (full && s.ssim).then(|| ssim_pair(size)))),
        Representation::Taxels => None,
    };
    let up = TAXEL_SSIM_SIZE * TAXEL_SSIM_SIZE * 3;
    let (mut pred_img, mut gt_img) = (vec![0f32; up], vec![0f32; up]);
    let mut pred_taxels = vec![0f32; TACTILE_DIM];
    let mut predictions = Vec::with_capacity(refs.len() * h * TACTILE_DIM);
    for chunk in refs.chunks(s.batch_size.max(1)) {
        let batch = build_batch(trials, chunk, c, h, repr, &s.device)?;
        let pred = model.forward(&batch, Mode::Eval)?.flatten_all()?.to_vec1::<f32>()?;
        let target = match repr {
            Representation::Image { .. } => batch.target()?.flatten_all()?.to_vec1::<f32>()?,
            Representation::Taxels => Vec::new(),
        };
        let per_frame = pred.len() / (chunk.len() * h);
        for (b, r) in chunk.iter().enumerate() {
            for t in 0..h {
                let frame = r.start + c + t;
                let gt = &trial.tactile[frame * TACTILE_DIM..(frame + 1) * TACTILE_DIM];
                let offset = (b * h + t) * per_frame;
                let p = &pred[offset..offset + per_frame];
                if let (Some(acc), Representation::Image { size }) = (image_acc.as_mut(), repr) {
                    let g = &target[offset..offset + per_frame];
                    acc.add(t, p, g, false, Some((p, g)));
                    image_to_taxels(p, size, &mut pred_taxels);
                } else {
                    pred_taxels.copy_from_slice(p);
                }
                let images = if taxel_acc.ssim.is_some() {
                    taxels_to_image(&pred_taxels, TAXEL_SSIM_SIZE, &mut pred_img);
                    taxels_to_image(gt, TAXEL_SSIM_SIZE, &mut gt_img);
                    Some((pred_img.as_slice(), gt_img.as_slice()))
                } else {
                    None
                };
                taxel_acc.add(t, &pred_taxels, gt, true, images);
                predictions.extend_from_slice(&pred_taxels);
            }
        }
    }
    let windows = refs.len();
    Ok(Scored {
        windows,
        starts: refs.iter().map(|r| r.start).collect(),
        predictions,
        taxels: taxel_acc.finish(windows, true),
        image: image_acc.map(|a| a.finish(windows, false)),
    })
}

/// Scores every `(trial, role)` of `jobs` on up to `threads` threads (0: all cores), trials
/// taken in turn from a shared queue; results come back in the order of `jobs`, equal to a
/// sequential run (each trial is scored independently).
pub fn score_trials(
    model: &dyn Model,
    trials: &[ScaledTrial],
    jobs: &[(usize, Role)],
    s: &EvalSettings,
    threads: usize,
) -> anyhow::Result<Vec<Scored>> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<anyhow::Result<Scored>>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.min(jobs.len()).max(1) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(&(index, role)) = jobs.get(i) else { break };
                let scored = score_trial(model, trials, index, role, s);
                results.lock().expect("no thread panicked holding the lock")[i] = Some(scored);
            });
        }
    });
    results.into_inner().expect("threads joined").into_iter().map(|r| r.expect("every job ran")).collect()
}

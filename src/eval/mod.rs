//! Evaluation (STUDY §6): every window of a trial predicted, scored per horizon step on the
//! 48 taxels (all models) and on the model's own images (image models), then averaged over
//! the trial's windows. Aggregation over trials, objects and seeds happens in [`crate::report`].

pub mod metrics;
mod scores;
pub mod ssim;

use crate::common::threads::on_pool;
use crate::data::image::{image_to_taxels, taxels_to_image};
use crate::data::splits::Role;
use crate::data::windows::{build_batch, window_starts};
use crate::data::{ScaledTrial, WindowRef, TACTILE_DIM, TAXELS};
use crate::models::{Mode, Model, Representation};
use crate::spec::{Spec, WindowStarts};
use candle_core::Device;
use metrics::PsnrConvention;
use ssim::{Ssim, SsimConvention};

pub use scores::{BestOf, StepScores, TrialScore};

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
    /// Samples per window for stochastic models (`info.features.stochastic`); deterministic
    /// models are always scored once.
    pub samples: usize,
    /// Device of the model.
    pub device: Device,
}

impl EvalSettings {
    /// The settings `spec` gives a model of context `context` evaluated over `horizon` steps
    /// on `device`.
    pub fn of(spec: &Spec, context: usize, horizon: usize, device: Device) -> Self {
        let e = &spec.evaluation;
        EvalSettings {
            context,
            horizon,
            starts: spec.preprocess.window_starts,
            batch_size: e.batch_size,
            train_stride: e.train_stride,
            test_stride: e.test_stride,
            ssim: e.ssim,
            samples: e.samples,
            device,
        }
    }

    /// The starts of the windows scored on a trial of `frames` frames in `role`: every
    /// `test_stride`-th window of a test trial, every `train_stride`-th of a train trial.
    /// Scoring, the slip forests' test samples and the dry run's window counts all use it.
    pub fn window_starts(&self, frames: usize, role: Role) -> Vec<usize> {
        let stride = if role.is_test() { self.test_stride } else { self.train_stride };
        window_starts(frames, self.context, self.horizon, stride, self.starts)
    }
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
    /// downsampled to 4×4. A stochastic model's sample 0.
    pub predictions: Vec<f32>,
    /// On the 48 taxels (several samples: the mean over them).
    pub taxels: StepScores,
    /// On the model's images.
    pub image: Option<StepScores>,
    /// With several samples per window: the best sample's scores.
    pub best_of: Option<BestOf>,
}

/// One trial's accumulators in both spaces.
struct Spaces {
    taxels: Accumulator,
    image: Option<Accumulator>,
}

impl Spaces {
    fn new(h: usize, full: bool, ssim: bool, repr: Representation) -> Self {
        let taxels = Accumulator::new(h, full, (full && ssim).then(|| ssim_pair(TAXEL_SSIM_SIZE)));
        let image = match repr {
            Representation::Image { size } => Some(Accumulator::new(h, full, (full && ssim).then(|| ssim_pair(size)))),
            Representation::Taxels => None,
        };
        Spaces { taxels, image }
    }

    /// Adds one window's h predicted taxel frames `[h, 48]` against the ground truth.
    fn add_taxels(&mut self, taxels: &[f32], gt: &[f32]) {
        let up = TAXEL_SSIM_SIZE * TAXEL_SSIM_SIZE * 3;
        let (mut pred_img, mut gt_img) = (vec![0f32; up], vec![0f32; up]);
        for (t, (p, g)) in taxels.chunks_exact(TACTILE_DIM).zip(gt.chunks_exact(TACTILE_DIM)).enumerate() {
            let images = if self.taxels.ssim.is_some() {
                taxels_to_image(p, TAXEL_SSIM_SIZE, &mut pred_img);
                taxels_to_image(g, TAXEL_SSIM_SIZE, &mut gt_img);
                Some((pred_img.as_slice(), gt_img.as_slice()))
            } else {
                None
            };
            self.taxels.add(t, p, g, true, images);
        }
    }

    /// Adds one window's h predicted images `[h, 3·S·S]` against the ground truth (image
    /// models; a no-op for the others).
    fn add_image(&mut self, image: &[f32], gt: &[f32]) {
        if let Some(acc) = self.image.as_mut() {
            let n = image.len() / acc.abs.len();
            for (t, (p, g)) in image.chunks_exact(n).zip(gt.chunks_exact(n)).enumerate() {
                acc.add(t, p, g, false, Some((p, g)));
            }
        }
    }

    fn finish(self, n: usize) -> (StepScores, Option<StepScores>) {
        (self.taxels.finish(n, true), self.image.map(|a| a.finish(n, false)))
    }
}

/// One sample's predictions for a batch of windows.
struct Drawn {
    /// `[B, h, 48]` taxels.
    taxels: Vec<f32>,
    /// `[B, h, 3, S, S]` images (image models).
    image: Option<Vec<f32>>,
}

impl Drawn {
    /// Window `b`'s taxels (`n` values per window).
    fn window_taxels(&self, b: usize, n: usize) -> &[f32] {
        &self.taxels[b * n..(b + 1) * n]
    }

    /// Window `b`'s images (`n` values per window), for image models.
    fn window_image(&self, b: usize, n: usize) -> Option<&[f32]> {
        self.image.as_ref().map(|img| &img[b * n..(b + 1) * n])
    }
}

/// Index of the smallest mean absolute error between each candidate and `gt` (the first on
/// ties).
fn best_sample<'a>(candidates: impl Iterator<Item = &'a [f32]>, gt: &[f32]) -> usize {
    let mut best = (0, f64::INFINITY);
    for (i, c) in candidates.enumerate() {
        let e = metrics::mae(c, gt);
        if e < best.1 {
            best = (i, e);
        }
    }
    best.0
}

/// Taken by a trial's predictions on a non-CPU device while other threads score theirs.
static GPU_TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Predicts every window of trial `index` and scores it. Train trials (`role`) get MAE only;
/// test trials get every metric. A stochastic model is run `s.samples` times per window
/// ([`Model::forward_sample`] with samples 0 .. N−1): the scores are the mean over samples,
/// and with N > 1 also the best of N (per window and space, the sample with the lowest
/// whole-horizon MAE); the kept predictions are sample 0's.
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
        s.window_starts(trial.len(), role).into_iter().map(|start| WindowRef { trial: index, start }).collect();
    let full = role.is_test();
    let info = model.info();
    let repr = info.representation;
    let samples = if info.features.stochastic { s.samples.max(1) } else { 1 };
    let mut mean = Spaces::new(h, full, s.ssim, repr);
    let mut best = (samples > 1).then(|| Spaces::new(h, full, s.ssim, repr));
    let mut predictions = Vec::with_capacity(refs.len() * h * TACTILE_DIM);
    let window_taxels = h * TACTILE_DIM;
    for chunk in refs.chunks(s.batch_size.max(1)) {
        // One trial at a time on a GPU (one stream, one cuBLAS handle); its metrics below run
        // beside the other trials' on the CPU.
        let device_turn = (!s.device.is_cpu()).then(|| GPU_TURN.lock().unwrap_or_else(|e| e.into_inner()));
        let batch = build_batch(trials, chunk, c, h, repr, &s.device)?;
        let target = match repr {
            Representation::Image { .. } => batch.target()?.flatten_all()?.to_vec1::<f32>()?,
            Representation::Taxels => Vec::new(),
        };
        // Per sample: the chunk's predicted taxels [B, h, 48] and (image models) images.
        let mut drawn: Vec<Drawn> = Vec::with_capacity(samples);
        for sample in 0..samples {
            let pred =
                on_pool(|| model.forward_sample(&batch, Mode::Eval, sample as u64)?.flatten_all()?.to_vec1::<f32>())?;
            drawn.push(match repr {
                Representation::Image { size } => {
                    let per_frame = pred.len() / (chunk.len() * h);
                    let mut taxels = vec![0f32; chunk.len() * window_taxels];
                    for (frame, out) in pred.chunks_exact(per_frame).zip(taxels.chunks_exact_mut(TACTILE_DIM)) {
                        image_to_taxels(frame, size, out);
                    }
                    Drawn { taxels, image: Some(pred) }
                }
                Representation::Taxels => Drawn { taxels: pred, image: None },
            });
        }
        drop(device_turn);
        predictions.extend_from_slice(&drawn[0].taxels);
        let window_image = target.len() / chunk.len().max(1);
        for (b, r) in chunk.iter().enumerate() {
            let first = r.start + c;
            let gt = &trial.tactile[first * TACTILE_DIM..(first + h) * TACTILE_DIM];
            let gt_image = &target[b * window_image..(b + 1) * window_image];
            for d in &drawn {
                mean.add_taxels(d.window_taxels(b, window_taxels), gt);
                if let Some(img) = d.window_image(b, window_image) {
                    mean.add_image(img, gt_image);
                }
            }
            if let Some(best) = best.as_mut() {
                let by_taxels = best_sample(drawn.iter().map(|d| d.window_taxels(b, window_taxels)), gt);
                best.add_taxels(drawn[by_taxels].window_taxels(b, window_taxels), gt);
                if repr != Representation::Taxels {
                    let by_image = best_sample(drawn.iter().filter_map(|d| d.window_image(b, window_image)), gt_image);
                    best.add_image(
                        drawn[by_image].window_image(b, window_image).expect("image models draw images"),
                        gt_image,
                    );
                }
            }
        }
    }
    let windows = refs.len();
    let (taxels, image) = mean.finish(windows * samples);
    let best_of = best.map(|b| {
        let (taxels, image) = b.finish(windows);
        BestOf { samples, taxels, image }
    });
    Ok(Scored { windows, starts: refs.iter().map(|r| r.start).collect(), predictions, taxels, image, best_of })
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

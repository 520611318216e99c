//! Winograd against im2col on every 3×3 / 5×5 stride-1 layer of the image models: the time of
//! one forward + backward pass of each path through STEPS uses of one binding of the weights,
//! as in a rollout (a ConvLSTM: STEPS steps from the zero state), in
//! interleaved rounds (medians of wall-clock time, and the ratio of the CPU time of all
//! threads, which other work on the machine disturbs less), and the largest relative
//! difference of the output and gradients.
//! Prints a Markdown table (the basis of the choice in `src/ops/conv/winograd.rs`).
//!
//! `RAYON_NUM_THREADS=1 cargo bench --bench winograd` (and `=2`); `-- ROUNDS STEPS` sets the
//! rounds (default 3) and steps (default 19, the study's rollout: 10 + 10 frames), `-- ROUNDS
//! STEPS FILTER` only the layers whose name contains FILTER, and `-- ROUNDS STEPS FILTER
//! winograd` (or `im2col`) runs that path alone, for a profiler.

#[path = "layer_shapes.rs"]
mod layer_shapes;

use layer_shapes::{forward_backward, relative, LAYERS};
use std::time::Instant;
use tactile_bench::ops::conv::winograd::{self, Choice};

/// Nanoseconds on a CPU of all this process's threads so far (Linux's schedstat), so that
/// other processes on the machine count less than in the wall-clock time.
fn cpu_ns() -> f64 {
    let tasks = std::fs::read_dir("/proc/self/task").expect("/proc/self/task");
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let rounds: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(3);
    let steps: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(19);
    let filter = args.get(2).cloned().unwrap_or_default();
    if let Some(path) = args.get(3) {
        let choice = if path == "winograd" { Choice::Always } else { Choice::Off };
        for s in LAYERS.iter().filter(|s| s.name.contains(&filter)) {
            winograd::set_choice(choice);
            (0..rounds).for_each(|_| drop(forward_backward(s, s.batch, steps)));
        }
        return;
    }
    println!("threads: {}, rounds: {rounds}, steps: {steps}\n", rayon::current_num_threads());
    println!(
        "| layer | k | in (const + planes + hidden) → out | image | batch | im2col ms | Winograd ms | ratio | CPU-time ratio | largest difference |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for s in LAYERS.iter().filter(|s| s.name.contains(&filter)) {
        let time = |choice: Choice| {
            winograd::set_choice(choice);
            let (start, cpu) = (Instant::now(), cpu_ns());
            let out = forward_backward(s, s.batch, steps);
            (start.elapsed().as_secs_f64() * 1e3, (cpu_ns() - cpu) * 1e-6, out)
        };
        let (_, _, reference) = time(Choice::Off);
        let (_, _, tiled) = time(Choice::Always);
        let worst = tiled.iter().zip(&reference).map(|((_, a), (_, b))| relative(a, b)).fold(0f32, f32::max);
        let (mut wall, mut cpu) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
        for _ in 0..rounds {
            for (i, choice) in [Choice::Off, Choice::Always].into_iter().enumerate() {
                let (w, c, _) = time(choice);
                wall[i].push(w);
                cpu[i].push(c);
            }
        }
        let [a, b] = wall.map(median);
        let [a_cpu, b_cpu] = cpu.map(median);
        let shape = format!("{} + {} + {} → {}", s.constants, s.planes, s.hidden, s.cout);
        println!(
            "| {} | {} | {shape} | {}² | {} | {a:.2} | {b:.2} | {:.2} | {:.2} | {worst:.1e} |",
            s.name,
            s.k,
            s.size,
            s.batch,
            b / a,
            b_cpu / a_cpu
        );
    }
}

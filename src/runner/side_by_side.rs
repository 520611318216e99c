//! `run --jobs N`: up to N cells computed at once, each on a thread of its own with its share
//! of the cores (its own rayon pool of `threads / N` threads, at least one, never more than
//! the spec's `training.threads`). Cells are independent — each trains, scores and writes its
//! own record from its own seed — so the records and tables are those of a sequential run;
//! an interrupted run resumes each unfinished cell from its checkpoint as usual.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Computes the cells `todo` (indices) with `compute`, `jobs` at a time (0 or 1: in order on
/// this thread), on pools sized from `threads` (`training.threads`, 0: all cores). After a
/// failure no further cell starts; the cells already running finish, and the first error is
/// returned, naming its cell (`name`).
pub(super) fn run(
    todo: &[usize],
    jobs: usize,
    threads: usize,
    name: &(dyn Fn(usize) -> String + Sync),
    compute: &(dyn Fn(usize) -> anyhow::Result<()> + Sync),
) -> anyhow::Result<()> {
    if jobs <= 1 || todo.len() <= 1 {
        return todo.iter().try_for_each(|&i| compute(i));
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = if threads == 0 { cores } else { threads };
    let share = (threads / jobs).clamp(1, threads);
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    eprintln!(
        "{} cells to compute, {} at a time, {share} thread{} each",
        todo.len(),
        jobs.min(todo.len()),
        if share == 1 { "" } else { "s" }
    );
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(todo.len()) {
            scope.spawn(|| {
                let pool = match rayon::ThreadPoolBuilder::new().num_threads(share).build() {
                    Ok(p) => p,
                    Err(e) => {
                        failed.store(true, Ordering::SeqCst);
                        first_error
                            .lock()
                            .expect("error slot")
                            .get_or_insert(anyhow::anyhow!("a thread pool for --jobs: {e}"));
                        return;
                    }
                };
                while !failed.load(Ordering::SeqCst) {
                    let Some(&i) = todo.get(next.fetch_add(1, Ordering::SeqCst)) else { break };
                    if let Err(e) = pool.install(|| compute(i)) {
                        failed.store(true, Ordering::SeqCst);
                        first_error.lock().expect("error slot").get_or_insert(e.context(format!("cell {}", name(i))));
                    }
                }
            });
        }
    });
    match first_error.into_inner().expect("threads joined") {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

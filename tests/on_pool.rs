//! `on_pool` runs the work on rayon's thread where the global pool has one (so that the
//! kernels' parallel loops run in place instead of being handed over one by one).

use tactile_bench::common::threads::on_pool;

#[test]
fn work_runs_on_the_pool_thread_where_the_pool_has_one() {
    rayon::ThreadPoolBuilder::new().num_threads(1).build_global().expect("the global pool is not built yet");
    assert_eq!(rayon::current_thread_index(), None, "the test's own thread is not the pool's");
    let (index, answer) = on_pool(|| (rayon::current_thread_index(), 6 * 7));
    assert_eq!((index, answer), (Some(0), 42));
}

//! Work splitting over `std::thread::scope` with fixed-size blocks, so that every result is
//! computed in the same order whatever the number of threads (deterministic reductions).

/// Environment variable that sets what `threads = 0` means: a process that runs several solvers
/// side by side (the exporter's step workers) gives each its share of the cores.
pub const THREADS_ENV: &str = "STEERMAP_NUM_THREADS";

/// Threads to use: `requested`, or when 0 the positive integer in [`THREADS_ENV`] if set, else
/// the machine's parallelism (at most 64).
pub fn thread_count(requested: usize) -> usize {
    let auto = || {
        std::env::var(THREADS_ENV)
            .ok()
            .and_then(|v| v.trim().parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    };
    let n = if requested == 0 { auto() } else { requested };
    n.clamp(1, 64)
}

/// Calls `work(block_index, chunk)` for each `block`-sized chunk of `data` (the last may be
/// shorter), spread over `threads` threads. Each chunk is processed by exactly one call, so the
/// result does not depend on the thread count.
pub fn for_each_chunk<T: Send, F>(data: &mut [T], block: usize, threads: usize, work: F)
where
    F: Fn(usize, &mut [T]) + Sync,
{
    let block = block.max(1);
    let chunks = data.len().div_ceil(block);
    if threads <= 1 || chunks <= 1 {
        for (b, chunk) in data.chunks_mut(block).enumerate() {
            work(b, chunk);
        }
        return;
    }
    // Hand the chunks out through a shared queue: a mutex-protected iterator.
    let queue = std::sync::Mutex::new(data.chunks_mut(block).enumerate());
    std::thread::scope(|scope| {
        for _ in 0..threads.min(chunks) {
            scope.spawn(|| {
                loop {
                    let next = match queue.lock() {
                        Ok(mut it) => it.next(),
                        Err(_) => None,
                    };
                    let Some((b, chunk)) = next else { break };
                    work(b, chunk);
                }
            });
        }
    });
}

/// [`for_each_chunk`] for work that runs faer matrix products: never on the calling thread.
/// faer's AVX-512 kernels (private-gemm-x86) return without `vzeroupper`, and on the thread
/// that ran them later non-VEX SSE code runs several times slower (measured: the low-rank
/// gradient pass ~4x at n = 600 on one thread). With one thread the chunks run on one scoped
/// worker, which takes that state with it when it ends; the results are the same either way.
pub fn for_each_chunk_off_thread<T: Send, F>(data: &mut [T], block: usize, threads: usize, work: F)
where
    F: Fn(usize, &mut [T]) + Sync,
{
    if threads <= 1 {
        std::thread::scope(|scope| {
            scope.spawn(|| for_each_chunk(data, block, 1, &work));
        });
    } else {
        for_each_chunk(data, block, threads, work);
    }
}

/// Calls `work(item)` for every item, handed out to `threads` threads through a shared queue.
/// Each item is processed by exactly one call, so results written through the items do not
/// depend on the thread count.
pub fn for_each_item<T: Send, F>(items: Vec<T>, threads: usize, work: F)
where
    F: Fn(T) + Sync,
{
    if threads <= 1 || items.len() <= 1 {
        items.into_iter().for_each(work);
        return;
    }
    let count = items.len();
    let queue = std::sync::Mutex::new(items.into_iter());
    std::thread::scope(|scope| {
        for _ in 0..threads.min(count) {
            scope.spawn(|| {
                loop {
                    let next = match queue.lock() {
                        Ok(mut it) => it.next(),
                        Err(_) => None,
                    };
                    let Some(item) = next else { break };
                    work(item);
                }
            });
        }
    });
}

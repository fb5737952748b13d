//! The kernels' parallel regions: a team of threads that wait for the next region by
//! spinning, not by handing their core away.
//!
//! A training step opens 41 regions (the 1-level UNet), 3–30 ms each, with serial work between
//! them. On rayon, a worker that runs out of work calls `sched_yield` 32 times before it
//! sleeps, and so does a thread waiting at a region's join. On a core shared with another
//! process (a render, a build) each of those yields hands the core to that process until the
//! next scheduler tick (4 ms at this kernel's 250 Hz), whatever the two priorities are: the
//! region waits for the yielding worker. Measured on a 2-core AMD EPYC (Zen 3), width 16, batch
//! 32, a `nice -n 10` busy loop beside `examples/step_time` (2026-12-24): rayon's step 0.24–0.28
//! s against 0.13–0.16 s quiet; the same binary with `sched_yield` replaced by a spin
//! (an `LD_PRELOAD` shim) 0.15–0.24 s; `perf sched record -- step_time 16 32 10 fast` shows
//! 340 context switches a step with 0.54 ms mean scheduling delay (quiet: 49, 0.15 ms). OpenMP's
//! threads (PyTorch's) spin before they sleep; PyTorch's step was no slower with the busy loop
//! beside it (docs/training.md, "Training on a busy machine").
//!
//! So the regions run here: the calling thread and `threads − 1` team workers take pieces of
//! `grain(items)` items off one counter; between regions a worker spins (with the CPU's
//! pause hint, never yielding) for [`SPIN`], then parks until the next region wakes it. A
//! region ends when every piece is done: a worker that was descheduled before it took a piece
//! holds nobody up, the caller takes the pieces itself. Each piece writes only its own items'
//! outputs and results are collected in item order, so no number depends on which thread ran
//! what (training stays bit-identical on resume).
//!
//! One region runs on the team at a time. A region opened while another runs (the in-process
//! APIs denoising from several threads, a region inside a piece) and a region asked to run on
//! one thread do not wait for the team: they run on rayon, as before, or on the calling thread.
//! The thread count follows rayon's for the calling context (`rayon::current_num_threads`: the
//! global pool, `RAYON_NUM_THREADS`), at most the cores the process may run on.

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// How long a team worker spins for the next region before it parks: longer than the serial
/// gaps between a step's regions (loss, optimiser, the tape's bookkeeping), short enough that a
/// finished training costs nothing.
pub(crate) const SPIN: Duration = Duration::from_millis(5);

/// One region: `pieces` pieces of a type-erased body that lives on the caller's stack.
struct Job {
    body: *const (dyn Fn(usize) + Sync),
    pieces: usize,
    /// The next piece to take (taking one past `pieces` means there is none left).
    next: AtomicUsize,
    /// Pieces finished.
    done: AtomicUsize,
    /// Team workers (by index) that may take part.
    workers: usize,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
}

// SAFETY: `body` is `Sync` and is called only while the caller waits in `run` (a piece is
// taken, and so `body` called, only while `next < pieces`, and `run` returns only when all
// `pieces` are done).
unsafe impl Send for Job {}
unsafe impl Sync for Job {}

impl Job {
    /// Take and run pieces until none is left.
    fn work(&self) {
        loop {
            let p = self.next.fetch_add(1, Ordering::Relaxed);
            if p >= self.pieces {
                return;
            }
            // SAFETY: see `impl Send for Job`: piece p < pieces is not done, so the caller is
            // still in `run` and `body` alive.
            let body = unsafe { &*self.body };
            if let Err(e) = catch_unwind(AssertUnwindSafe(|| body(p))) {
                self.panic
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .get_or_insert(e);
            }
            self.done.fetch_add(1, Ordering::Release);
        }
    }
}

struct Worker {
    thread: Thread,
    parked: Arc<AtomicBool>,
}

struct Team {
    /// Held by the region running on the team.
    busy: Mutex<()>,
    /// Bumped once per region.
    generation: Arc<AtomicU64>,
    job: Arc<Mutex<Option<Arc<Job>>>>,
    workers: Mutex<Vec<Worker>>,
}

fn team() -> &'static Team {
    static TEAM: OnceLock<Team> = OnceLock::new();
    TEAM.get_or_init(|| Team {
        busy: Mutex::new(()),
        generation: Arc::new(AtomicU64::new(0)),
        job: Arc::new(Mutex::new(None)),
        workers: Mutex::new(vec![]),
    })
}

impl Team {
    /// Start workers until there are `want`.
    fn grow(&self, want: usize) -> std::io::Result<()> {
        let mut workers = self.workers.lock().unwrap_or_else(|e| e.into_inner());
        while workers.len() < want {
            let index = workers.len();
            let parked = Arc::new(AtomicBool::new(false));
            let (gen, job, flag) = (self.generation.clone(), self.job.clone(), parked.clone());
            let seen = gen.load(Ordering::SeqCst);
            let handle = std::thread::Builder::new()
                .name(format!("lightspeed-team-{index}"))
                .spawn(move || worker(index, seen, &gen, &job, &flag))?;
            workers.push(Worker {
                thread: handle.thread().clone(),
                parked,
            });
        }
        Ok(())
    }
}

fn worker(
    index: usize,
    mut seen: u64,
    generation: &AtomicU64,
    slot: &Mutex<Option<Arc<Job>>>,
    parked: &AtomicBool,
) {
    let mut last = Instant::now();
    loop {
        let g = generation.load(Ordering::Acquire);
        if g == seen {
            if last.elapsed() < SPIN {
                for _ in 0..64 {
                    std::hint::spin_loop();
                }
                continue;
            }
            // Park, unless a region came after the flag went up: `run` bumps the generation
            // and then reads the flag (both SeqCst), so one of the two sees the other.
            parked.store(true, Ordering::SeqCst);
            if generation.load(Ordering::SeqCst) == seen {
                std::thread::park();
            }
            parked.store(false, Ordering::SeqCst);
            continue;
        }
        seen = g;
        let job = slot.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if let Some(job) = job {
            if index < job.workers {
                job.work();
                last = Instant::now();
            }
        }
    }
}

/// Run `body(p)` for every piece `p` in `0..pieces`, on the calling thread and up to
/// `threads − 1` team workers; returns when all are done. A panic in a piece is raised here
/// once every piece has finished.
fn run(pieces: usize, threads: usize, body: &(dyn Fn(usize) + Sync)) {
    let t = team();
    let fallback = || {
        use rayon::prelude::*;
        (0..pieces).into_par_iter().for_each(body)
    };
    if rayon::current_thread_index().is_some() {
        // inside a rayon pool (a runtime's own): its other workers are busy beside this one
        return fallback();
    }
    let guard = match t.busy.try_lock() {
        Ok(g) => g,
        Err(_) => return fallback(),
    };
    if t.grow(threads - 1).is_err() {
        drop(guard);
        return fallback();
    }
    // SAFETY (lifetime): the job's `body` is only called while this function waits below.
    let body: *const (dyn Fn(usize) + Sync + '_) = body;
    let body: *const (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(body) };
    let job = Arc::new(Job {
        body,
        pieces,
        next: AtomicUsize::new(0),
        done: AtomicUsize::new(0),
        workers: threads - 1,
        panic: Mutex::new(None),
    });
    *t.job.lock().unwrap_or_else(|e| e.into_inner()) = Some(job.clone());
    t.generation.fetch_add(1, Ordering::SeqCst);
    for w in t
        .workers
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .take(threads - 1)
    {
        if w.parked.load(Ordering::SeqCst) {
            w.thread.unpark();
        }
    }
    job.work();
    while job.done.load(Ordering::Acquire) < pieces {
        std::hint::spin_loop();
    }
    *t.job.lock().unwrap_or_else(|e| e.into_inner()) = None;
    drop(guard);
    let panic = job.panic.lock().unwrap_or_else(|e| e.into_inner()).take();
    if let Some(e) = panic {
        resume_unwind(e);
    }
}

/// The cores this process may run on: the team never has more threads than that, since a
/// spinning thread beside another of the team on one core only takes its time.
fn cores() -> usize {
    static CORES: OnceLock<usize> = OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// The results' buffer, written by the pieces at disjoint indices.
struct Out<T>(*mut T);
impl<T> Clone for Out<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Out<T> {}
// SAFETY: each index is written by exactly one piece.
unsafe impl<T: Send> Sync for Out<T> {}
unsafe impl<T: Send> Send for Out<T> {}

/// `items` as a shared slice whose elements the pieces take by disjoint index ranges.
struct Items<'a, I>(&'a [UnsafeCell<I>]);
// SAFETY: each element is reached by exactly one piece (disjoint ranges), so handing out
// `&mut I` from several threads is sound for `I: Send`.
unsafe impl<I: Send> Sync for Items<'_, I> {}
impl<I> Items<'_, I> {
    fn get(&self, i: usize) -> *mut I {
        self.0[i].get()
    }
}

/// `f(state, i, &mut items[i])` for every item, in pieces of [`super::grain`] items, each
/// piece with its own `init()` state; the results in item order. The one parallel loop of the
/// kernels: every region of a training step is one call.
pub(crate) fn map_mut_init<I: Send, S, T: Send>(
    items: &mut [I],
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize, &mut I) -> T + Sync,
) -> Vec<T> {
    let n = items.len();
    let grain = super::grain(n);
    let pieces = n.div_ceil(grain);
    let threads = rayon::current_num_threads().clamp(1, cores());
    let mut out: Vec<T> = Vec::with_capacity(n);
    let dst = Out(out.spare_capacity_mut().as_mut_ptr() as *mut T);
    // SAFETY: UnsafeCell<I> has I's layout; the exclusive borrow of `items` is held for the
    // call.
    let cells = Items(unsafe { &*(items as *mut [I] as *const [UnsafeCell<I>]) });
    let body = |p: usize| {
        let d = dst;
        let mut state = init();
        for i in p * grain..((p + 1) * grain).min(n) {
            // SAFETY: piece p alone reaches items and outputs p·grain .. (p+1)·grain.
            let item = unsafe { &mut *cells.get(i) };
            let r = f(&mut state, i, item);
            unsafe { d.0.add(i).write(r) };
        }
    };
    if threads == 1 || pieces <= 1 {
        (0..pieces).for_each(body);
    } else {
        run(pieces, threads, &body);
    }
    // SAFETY: `run` returned normally, so every piece ran and wrote each of its items' result.
    unsafe { out.set_len(n) };
    out
}

/// [`map_mut_init`] over the indices `0..n`.
pub(crate) fn map_init<S, T: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    f: impl Fn(&mut S, usize) -> T + Sync,
) -> Vec<T> {
    map_mut_init(&mut vec![(); n], init, |s, i, _| f(s, i))
}

/// [`map_mut_init`] without a per-piece state or results.
pub(crate) fn for_each_mut<I: Send>(items: &mut [I], f: impl Fn(usize, &mut I) + Sync) {
    map_mut_init(items, || (), |_, i, item| f(i, item));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn squares(n: usize) -> Vec<usize> {
        map_init(
            n,
            || 0usize,
            |calls, i| {
                *calls += 1;
                i * i
            },
        )
    }

    #[test]
    fn results_come_in_item_order_for_every_size() {
        for n in [0, 1, 2, 7, 16, 17, 100, 1001] {
            assert_eq!(squares(n), (0..n).map(|i| i * i).collect::<Vec<_>>(), "{n}");
        }
        let mut items: Vec<usize> = (0..500).collect();
        for_each_mut(&mut items, |i, v| *v += i);
        assert_eq!(items, (0..500).map(|i| 2 * i).collect::<Vec<_>>());
    }

    #[test]
    fn a_piece_runs_its_items_in_order_with_one_state() {
        // each piece's state counts its items: the counts restart once per piece
        let n = 64;
        let runs = map_init(
            n,
            || 0usize,
            |k, _| {
                *k += 1;
                *k
            },
        );
        let g = super::super::grain(n);
        for (i, &k) in runs.iter().enumerate() {
            assert_eq!(k, i % g + 1, "item {i} of pieces of {g}");
        }
    }

    #[test]
    fn a_panic_in_a_piece_reaches_the_caller_and_the_team_goes_on() {
        let r = catch_unwind(|| {
            map_init(
                200,
                || (),
                |_, i| {
                    assert!(i != 150, "piece failed at 150");
                    i
                },
            )
        });
        let e = r.expect_err("the panic must reach the caller");
        let msg = e
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| e.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        assert!(msg.contains("piece failed at 150"), "{msg}");
        assert_eq!(squares(300), (0..300).map(|i| i * i).collect::<Vec<_>>());
    }

    #[test]
    fn regions_from_several_threads_and_nested_regions_agree() {
        let want: Vec<usize> = (0..400).map(|i| i * i).collect();
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..4)
                .map(|_| s.spawn(|| (0..20).map(|_| squares(400)).collect::<Vec<_>>()))
                .collect();
            for h in hs {
                for got in h.join().unwrap() {
                    assert_eq!(got, want);
                }
            }
        });
        let nested = map_init(8, || (), |_, i| squares(50).iter().sum::<usize>() + i);
        let s: usize = (0..50).map(|i| i * i).sum();
        assert_eq!(nested, (0..8).map(|i| s + i).collect::<Vec<_>>());
        // inside a rayon pool the region runs on that pool
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| squares(400)), want);
    }
}

//! The threads the CPU kernels split their work over: the calling thread and `threads − 1`
//! workers that stay awake between kernel calls.
//!
//! A model step is a few hundred kernel calls of 20 µs to 2 ms each, with a little serial
//! work between them. A pool whose idle workers go to sleep at once (rayon's, which the
//! kernels used before) wakes them through the OS on every call; on the 2-CPU guests we
//! measure on a wake-up takes about as long as a 50 µs part, so a call of two such parts
//! ran serially (49 µs of serial work then two 48 µs parts: 142 µs with rayon, 95 µs with
//! this team, 97 µs ideal). Here the caller runs parts itself and the workers spin for
//! [`SPIN`] after a call before they park, as OpenMP runtimes do with an active wait
//! policy.
//!
//! Protocol of one [`Team::run`] (`parts` parts, each run exactly once):
//! - The caller publishes the job (a pointer to a closure on its stack) and `parts`, then
//!   a new *ticket* `epoch << 32 | 0`; the ticket's low half is the next unclaimed part.
//! - Every thread (the caller included) claims parts by a compare-and-swap of the ticket
//!   that keeps its epoch, runs each and counts it done. A part is dereferenced only after
//!   its claim succeeded, and the caller returns only once all parts are done, so the job
//!   outlives every use of it; a thread that sees a newer epoch or no part left stops.
//! - Before it returns, the caller *closes* the epoch: the ticket becomes `epoch << 32 |
//!   CLOSED`, past any part. A worker still in this epoch's `work` may next read the
//!   following call's `parts`, published after the close; without it, that worker's
//!   compare-and-swap on the old ticket would still succeed and claim a part of the new
//!   job a second time (seen: a part run twice, a worker on a freed job).
//! - A panicking part is caught, the others finish, and the caller resumes the panic.
//!
//! A call made while the team is busy (from inside a part, or from a second thread on the
//! same context) runs its parts inline on its own thread.
//!
//! [`Team::run_balanced`] is `run` with one contiguous range of units per thread, whose
//! boundary follows the thread that has been finishing later (see `team/balance.rs`): for
//! work whose parts carry fixed costs that finer, dynamically claimed parts would repeat.

use std::any::Any;
use std::ops::Range;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::cpu::disjoint::DisjointOut;
use balance::CallerShare;

mod balance;

thread_local! {
    /// Whether this thread is a team's worker (the timing of [`Team::run_balanced`]).
    static IS_WORKER: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// How long an idle worker spins for the next call before it parks.
pub const SPIN: Duration = Duration::from_micros(200);

/// Spins before the time is checked (an `Instant::now` costs about 20 ns).
const SPINS_PER_CHECK: u32 = 64;

/// The low half of a closed epoch's ticket: no part has this index.
const CLOSED: u64 = u32::MAX as u64;

/// The most parts one call may have (the ticket's low half, below [`CLOSED`]).
const MAX_PARTS: usize = u32::MAX as usize - 1;

type Part<'a> = dyn Fn(usize) + Sync + 'a;

/// The job of one epoch, on the caller's stack.
struct Job<'a> {
    part: &'a Part<'a>,
}

struct Shared {
    /// `epoch << 32 | next unclaimed part`.
    ticket: AtomicU64,
    /// `*const Job` of the current epoch.
    job: AtomicPtr<()>,
    /// Parts of the current epoch.
    parts: AtomicUsize,
    /// Parts of the current epoch that have finished.
    done: AtomicUsize,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
    /// Workers parked (or about to park) on `wake`.
    sleepers: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
    shutdown: AtomicBool,
}

fn epoch_of(ticket: u64) -> u32 {
    (ticket >> 32) as u32
}

impl Shared {
    /// Claims and runs parts of `epoch` until none is left.
    fn work(&self, epoch: u32) {
        let mut t = self.ticket.load(Ordering::Acquire);
        loop {
            if epoch_of(t) != epoch {
                return;
            }
            let i = (t & u64::from(u32::MAX)) as usize;
            // A closed epoch's index (`CLOSED`) is past any `parts`; a `parts` newer than
            // `t` was published after the close, so the compare-and-swap below fails.
            if i >= self.parts.load(Ordering::Acquire) {
                return;
            }
            match self
                .ticket
                .compare_exchange_weak(t, t + 1, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => {}
                Err(now) => {
                    t = now;
                    continue;
                }
            }
            // SAFETY: part `i` of `epoch` is claimed and not yet done, so the caller of
            // `epoch` is still waiting in `run` and its `Job` is alive; the acquire CAS on
            // the ticket it published (after the job pointer) makes that pointer visible.
            let job = unsafe { &*(self.job.load(Ordering::Acquire) as *const Job<'_>) };
            if let Err(p) = catch_unwind(AssertUnwindSafe(|| (job.part)(i))) {
                self.panic
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .get_or_insert(p);
            }
            self.done.fetch_add(1, Ordering::Release);
            t = self.ticket.load(Ordering::Acquire);
        }
    }

    /// Waits for an epoch other than `seen` (or shutdown): spins for [`SPIN`], then parks.
    fn next_epoch(&self, seen: u32) -> Option<u32> {
        let start = Instant::now();
        let mut spins = 0u32;
        loop {
            if self.shutdown.load(Ordering::Acquire) {
                return None;
            }
            let e = epoch_of(self.ticket.load(Ordering::Acquire));
            if e != seen {
                return Some(e);
            }
            spins += 1;
            if spins.is_multiple_of(SPINS_PER_CHECK) && start.elapsed() > SPIN {
                break;
            }
            std::hint::spin_loop();
        }
        let mut guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        // SeqCst with the caller's ticket store and sleeper check: either the caller sees
        // this sleeper and notifies under the lock, or this load sees its new ticket.
        self.sleepers.fetch_add(1, Ordering::SeqCst);
        let woken = loop {
            if self.shutdown.load(Ordering::SeqCst) {
                break None;
            }
            let e = epoch_of(self.ticket.load(Ordering::SeqCst));
            if e != seen {
                break Some(e);
            }
            guard = self.wake.wait(guard).unwrap_or_else(|e| e.into_inner());
        };
        self.sleepers.fetch_sub(1, Ordering::SeqCst);
        woken
    }

    fn notify_all(&self) {
        let _guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        self.wake.notify_all();
    }
}

/// The calling thread plus `threads − 1` workers (see the module docs).
pub struct Team {
    shared: Arc<Shared>,
    /// Held by the call that owns the team; a call that cannot take it runs inline.
    caller: Mutex<()>,
    workers: Vec<JoinHandle<()>>,
    /// How [`run_balanced`](Self::run_balanced) divides its units.
    share: CallerShare,
}

impl std::fmt::Debug for Team {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Team")
            .field("threads", &self.threads())
            .finish()
    }
}

impl Team {
    /// A team of `threads` threads (at least 1): the caller and `threads − 1` workers.
    pub fn new(threads: usize) -> Self {
        let shared = Arc::new(Shared {
            ticket: AtomicU64::new(0),
            job: AtomicPtr::new(std::ptr::null_mut()),
            parts: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            panic: Mutex::new(None),
            sleepers: AtomicUsize::new(0),
            lock: Mutex::new(()),
            wake: Condvar::new(),
            shutdown: AtomicBool::new(false),
        });
        let workers = (1..threads.max(1))
            .map(|i| {
                let shared = shared.clone();
                std::thread::Builder::new()
                    .name(format!("ecovla-kernel-{i}"))
                    .spawn(move || {
                        IS_WORKER.set(true);
                        let mut seen = 0;
                        while let Some(epoch) = shared.next_epoch(seen) {
                            seen = epoch;
                            shared.work(epoch);
                        }
                    })
                    .expect("spawning a kernel worker thread")
            })
            .collect();
        Self {
            shared,
            caller: Mutex::new(()),
            workers,
            share: CallerShare::default(),
        }
    }

    /// Threads a call splits over, the caller included.
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Runs `part(i)` for every `i < parts`, each once, on the caller and the workers;
    /// returns when all have finished. Parts must not depend on which thread runs them.
    pub fn run(&self, parts: usize, part: impl Fn(usize) + Sync) {
        let inline = |part: &dyn Fn(usize)| (0..parts).for_each(part);
        if parts <= 1 || self.workers.is_empty() || parts > MAX_PARTS {
            return inline(&part);
        }
        let owner = match self.caller.try_lock() {
            Ok(g) => g,
            // A part's panic was resumed while the owner held it; the team is sound.
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return inline(&part),
        };
        let s = &*self.shared;
        let job = Job { part: &part };
        s.done.store(0, Ordering::Relaxed);
        s.parts.store(parts, Ordering::Release);
        s.job
            .store(&job as *const Job<'_> as *mut (), Ordering::Release);
        // Only the owner writes the epoch, so this load sees the last one.
        let epoch = epoch_of(s.ticket.load(Ordering::Relaxed)).wrapping_add(1);
        s.ticket.store(u64::from(epoch) << 32, Ordering::SeqCst);
        if s.sleepers.load(Ordering::SeqCst) > 0 {
            s.notify_all();
        }
        s.work(epoch);
        let start = Instant::now();
        let mut spins = 0u32;
        while s.done.load(Ordering::Acquire) < parts {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(SPINS_PER_CHECK) && start.elapsed() > SPIN {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        // Every part is claimed and done: close the epoch before the next call publishes
        // its `parts` (see the module docs). A worker whose compare-and-swap saw the open
        // ticket fails against this one; one that reads the next `parts` has seen it.
        s.ticket
            .store(u64::from(epoch) << 32 | CLOSED, Ordering::SeqCst);
        let panic = s.panic.lock().unwrap_or_else(|e| e.into_inner()).take();
        drop(owner);
        if let Some(p) = panic {
            resume_unwind(p);
        }
    }

    /// `part(range)` over contiguous ranges that cover `0..units`, one per thread (fewer
    /// if there are fewer units): after each call the side that ended first gets more units
    /// in the next (see `team/balance.rs`), so that a CPU slowed by something else does
    /// not hold every call up.
    /// For work of equal units whose parts have fixed costs that finer parts would repeat
    /// (the GEMM's A packing); `part` must not depend on which ranges it is given.
    pub fn run_balanced(&self, units: usize, part: impl Fn(Range<usize>) + Sync) {
        let parts = self.threads().min(units);
        if parts <= 1 {
            if units > 0 {
                part(0..units);
            }
            return;
        }
        let split = self.share.split(units, parts);
        let start = Instant::now();
        // Nanoseconds from `start`: when part 0 ended if the caller ran it, and when the
        // last part a worker ran ended.
        let caller_end = AtomicU64::new(0);
        let worker_end = AtomicU64::new(0);
        let workers_ran_all = AtomicBool::new(true);
        self.run(parts, |i| {
            part(split.range(i));
            let end = start.elapsed().as_nanos() as u64;
            match (i, IS_WORKER.get()) {
                (0, false) => caller_end.store(end, Ordering::Relaxed),
                (_, true) if i > 0 => {
                    worker_end.fetch_max(end, Ordering::Relaxed);
                }
                _ => workers_ran_all.store(false, Ordering::Relaxed),
            }
        });
        let (c, w) = (
            caller_end.load(Ordering::Relaxed),
            worker_end.load(Ordering::Relaxed),
        );
        // Only a call whose part 0 the caller ran and whose other parts the workers ran
        // says where the boundary should move (an inline call, or one whose parked worker
        // left its part to the caller, does not).
        if c > 0 && w > 0 && workers_ran_all.load(Ordering::Relaxed) {
            self.share
                .observe(Duration::from_nanos(c), Duration::from_nanos(w));
        }
    }

    /// Moves the boundary of the next [`run_balanced`](Self::run_balanced) call as a
    /// caller `rho` times as fast as the workers would (tests of kernels' uneven splits).
    #[cfg(test)]
    pub(crate) fn skew_next_split(&self, rho: f32) {
        self.share.set_rho(rho);
    }

    /// `f(i, chunk)` for the `chunk`-long pieces of `data` (the last may be shorter), in
    /// parallel.
    pub fn for_each_chunk_mut<T: Send>(
        &self,
        data: &mut [T],
        chunk: usize,
        f: impl Fn(usize, &mut [T]) + Sync,
    ) {
        assert!(chunk > 0, "for_each_chunk_mut: a chunk of 0 elements");
        let len = data.len();
        let base = DisjointOut(data.as_mut_ptr());
        self.run(len.div_ceil(chunk), |i| {
            let start = i * chunk;
            let n = chunk.min(len - start);
            // SAFETY: part `i` alone gets elements `[i·chunk, i·chunk + n)` of `data`, which
            // `run` borrows mutably until every part has finished.
            let piece = unsafe { std::slice::from_raw_parts_mut(base.get().add(start), n) };
            f(i, piece)
        });
    }

    /// `f(i, &mut items[i])` for every item, in parallel, one part per item.
    pub fn for_each_mut<T: Send>(&self, items: &mut [T], f: impl Fn(usize, &mut T) + Sync) {
        self.for_each_chunk_mut(items, 1, |i, one| f(i, &mut one[0]));
    }

    /// `f(&mut state, item)` for every item, in parallel: the items are split into about
    /// eight contiguous runs per thread (claimed as threads come free, which evens out
    /// uneven items), each with its own `init()` state.
    pub fn for_each_init<T: Send, S>(
        &self,
        items: &mut [T],
        init: impl Fn() -> S + Sync,
        f: impl Fn(&mut S, &mut T) + Sync,
    ) {
        let per = items.len().div_ceil(8 * self.threads()).max(1);
        self.for_each_chunk_mut(items, per, |_, run| {
            let mut state = init();
            run.iter_mut().for_each(|item| f(&mut state, item));
        });
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        self.shared.notify_all();
        for w in self.workers.drain(..) {
            // A worker catches its parts' panics, so it only ends by returning.
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_ranges_cover_every_unit_once() {
        for threads in [1, 2, 3] {
            let team = Team::new(threads);
            for units in 0..40 {
                let seen: Vec<AtomicUsize> = (0..units).map(|_| AtomicUsize::new(0)).collect();
                let calls = AtomicUsize::new(0);
                team.run_balanced(units, |r| {
                    assert!(!r.is_empty());
                    calls.fetch_add(1, Ordering::Relaxed);
                    r.for_each(|u| {
                        seen[u].fetch_add(1, Ordering::Relaxed);
                    });
                });
                assert!(seen.iter().all(|s| s.load(Ordering::Relaxed) == 1));
                assert_eq!(calls.load(Ordering::Relaxed), threads.min(units));
            }
        }
    }

    /// Units that take ten times as long on the worker (sleeps, so that other tests'
    /// threads competing for the CPUs do not blur the contrast): part 0, the caller's,
    /// grows well past half, towards the bound of 3/4. The test reads the boundary (the
    /// length of the range starting at 0), not who ran it: on a loaded machine a worker
    /// may claim part 0 of a call first, which that call then does not measure.
    #[test]
    fn a_slow_worker_gets_the_smaller_range() {
        let team = Team::new(2);
        let units = 24;
        let first_units = AtomicUsize::new(0);
        for _ in 0..60 {
            team.run_balanced(units, |r| {
                let per_unit = Duration::from_micros(if IS_WORKER.get() { 200 } else { 20 });
                if r.start == 0 {
                    first_units.store(r.len(), Ordering::Relaxed);
                }
                std::thread::sleep(per_unit * r.len() as u32);
            });
        }
        let last = first_units.load(Ordering::Relaxed);
        assert!(last >= 16, "part 0's last range: {last} of {units}");
    }

    #[test]
    fn every_part_runs_once_across_many_calls() {
        for threads in [1, 2, 3, 5] {
            let team = Team::new(threads);
            assert_eq!(team.threads(), threads);
            for parts in [0, 1, 2, 3, 7, 64, 1000] {
                for _ in 0..50 {
                    let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
                    team.run(parts, |i| {
                        hits[i].fetch_add(1, Ordering::Relaxed);
                    });
                    assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
                }
            }
        }
    }

    /// A worker still in the last call's `work` when the next call publishes more parts
    /// must not claim one through the old ticket: calls of 1 to 6 parts back to back, each
    /// part counted, each count 1 when its call returns.
    #[test]
    fn back_to_back_calls_of_growing_part_counts_run_each_part_once() {
        for threads in [2, 3, 5] {
            let team = Team::new(threads);
            let hits: Vec<AtomicUsize> = (0..6).map(|_| AtomicUsize::new(0)).collect();
            for round in 0..1_000_000usize {
                let parts = 1 + round % 6;
                team.run(parts, |i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                });
                for (i, h) in hits.iter().enumerate() {
                    let n = h.swap(0, Ordering::Relaxed);
                    let want = usize::from(i < parts);
                    assert_eq!(
                        n, want,
                        "{threads} threads, round {round}: part {i} ran {n}×"
                    );
                }
            }
        }
    }

    /// Runs two parts, each waiting (up to 10 s) until both have started: only a call whose
    /// second part runs on another thread finishes before the deadline. Returns the number
    /// of threads seen.
    fn two_parts_meet(team: &Team) -> usize {
        let ids = Mutex::new(std::collections::HashSet::new());
        team.run(2, |_| {
            ids.lock().unwrap().insert(std::thread::current().id());
            let start = Instant::now();
            while ids.lock().unwrap().len() < 2 && start.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_micros(100));
            }
        });
        let n = ids.lock().unwrap().len();
        n
    }

    #[test]
    fn parts_run_on_more_than_one_thread() {
        let team = Team::new(2);
        for _ in 0..5 {
            assert_eq!(two_parts_meet(&team), 2);
        }
    }

    #[test]
    fn a_parked_worker_wakes_for_the_next_call() {
        let team = Team::new(2);
        std::thread::sleep(SPIN * 20);
        assert_eq!(two_parts_meet(&team), 2, "the parked worker took no part");
    }

    #[test]
    fn nested_and_concurrent_calls_run_inline_and_complete() {
        let team = Arc::new(Team::new(2));
        let total = AtomicUsize::new(0);
        team.run(4, |_| {
            team.run(3, |_| {
                total.fetch_add(1, Ordering::Relaxed);
            })
        });
        assert_eq!(total.load(Ordering::Relaxed), 12);
        let callers: Vec<_> = (0..3)
            .map(|_| {
                let team = team.clone();
                std::thread::spawn(move || {
                    let n = AtomicUsize::new(0);
                    for _ in 0..200 {
                        team.run(5, |_| {
                            n.fetch_add(1, Ordering::Relaxed);
                        });
                    }
                    n.load(Ordering::Relaxed)
                })
            })
            .collect();
        for c in callers {
            assert_eq!(c.join().unwrap(), 1000);
        }
    }

    #[test]
    fn a_panicking_part_reaches_the_caller_after_the_others_finish() {
        let team = Team::new(2);
        let finished = AtomicUsize::new(0);
        let r = catch_unwind(AssertUnwindSafe(|| {
            team.run(6, |i| {
                if i == 2 {
                    panic!("part 2 fails");
                }
                std::thread::sleep(Duration::from_millis(1));
                finished.fetch_add(1, Ordering::Relaxed);
            })
        }));
        let msg = r.unwrap_err();
        assert_eq!(msg.downcast_ref::<&str>(), Some(&"part 2 fails"));
        assert_eq!(finished.load(Ordering::Relaxed), 5);
        // The team still works afterwards.
        let n = AtomicUsize::new(0);
        team.run(4, |_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 4);
    }

    #[test]
    fn chunks_cover_the_slice_once() {
        let team = Team::new(3);
        let mut v = vec![0u32; 1003];
        team.for_each_chunk_mut(&mut v, 10, |i, c| {
            for (j, x) in c.iter_mut().enumerate() {
                *x += (i * 10 + j) as u32;
            }
        });
        assert!(v.iter().enumerate().all(|(i, &x)| x == i as u32));
    }

    #[test]
    fn init_states_see_each_item_once() {
        let team = Team::new(2);
        let mut items: Vec<usize> = (0..37).collect();
        let states = AtomicUsize::new(0);
        team.for_each_init(
            &mut items,
            || states.fetch_add(1, Ordering::Relaxed),
            |_, x| *x *= 2,
        );
        assert!(items.iter().enumerate().all(|(i, &x)| x == 2 * i));
        assert!(states.load(Ordering::Relaxed) <= 16);
    }

    #[test]
    fn dropping_the_team_ends_its_workers() {
        for _ in 0..20 {
            let team = Team::new(4);
            team.run(8, |_| {});
            drop(team);
        }
    }
}

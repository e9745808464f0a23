//! Single-threaded sgemm candidates at the learner update's shapes:
//! `cargo bench -p lcrl-nn --bench gemm`.
//!
//! Candidates: `matrixmultiply::sgemm` (0.3) and the `gemm` crate (0.19,
//! `Parallelism::None`), called with the strides `lcrl-nn` uses. The products are those of
//! one LC-TD3 update on 8d (batch 256, hidden 256-256, critic input 16, actor 8 → 8) that
//! reach sgemm (products with a dimension of 1 take `lcrl-nn`'s own loops), each with how
//! often it occurs per update. Time per call is the fastest of 100 chunks of ~2 ms; the
//! candidates run round-robin, one chunk each per round, so a burst of load elsewhere on
//! the shared machine slows one round of everyone rather than every chunk of one.
//!
//! Before timing, each row checks that both candidates give the same C to rounding.
//! A counting global allocator reports how many allocations (and bytes) one call of each
//! candidate makes, and the "alloc" column times replaying exactly those allocations
//! (allocate all, free all) without the product: the per-call allocation's own cost.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::RefCell;
use std::hint::black_box;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Counts allocations while `RECORDING` is set, remembering their layouts (in a
/// thread-local list that is itself allocated before recording starts).
struct Counting;

static RECORDING: AtomicBool = AtomicBool::new(false);

thread_local! {
    static SEEN: RefCell<Vec<Layout>> = RefCell::new(Vec::with_capacity(1024));
}

// SAFETY: forwards every call to `System`; the bookkeeping never allocates (the list's
// capacity is reserved up front and pushes beyond it are dropped).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if RECORDING.load(Ordering::Relaxed) {
            let _ = SEEN.try_with(|s| {
                if let Ok(mut s) = s.try_borrow_mut()
                    && s.len() < s.capacity()
                {
                    s.push(layout);
                }
            });
        }
        // SAFETY: same contract as ours.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Pattern {
    /// x Wᵀ: A row-major, B = W [o, i] read transposed.
    Forward,
    /// δᵀ x: A = δ [B, o] read transposed, B row-major, C accumulated (beta 1).
    WeightGrad,
    /// δ W: both row-major, B a column block of W with row stride `ld`.
    InputGrad { ld: usize },
}

/// (m, k, n, pattern, occurrences in one LC-TD3 update on 8d).
const PRODUCTS: [(usize, usize, usize, Pattern, usize); 11] = [
    (256, 256, 256, Pattern::Forward, 6),
    (256, 256, 256, Pattern::WeightGrad, 4),
    (256, 256, 256, Pattern::InputGrad { ld: 256 }, 6),
    (256, 16, 256, Pattern::Forward, 5),
    (256, 256, 16, Pattern::WeightGrad, 3),
    (256, 256, 8, Pattern::InputGrad { ld: 16 }, 2),
    (256, 8, 256, Pattern::Forward, 1),
    (256, 256, 8, Pattern::Forward, 1),
    (256, 256, 8, Pattern::WeightGrad, 1),
    (8, 256, 256, Pattern::WeightGrad, 1),
    (256, 8, 256, Pattern::InputGrad { ld: 256 }, 1),
];

/// One product's operands and strides; `c` is dense row-major m×n.
struct Operands {
    m: usize,
    k: usize,
    n: usize,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    rsa: usize,
    csa: usize,
    rsb: usize,
    csb: usize,
    beta: f32,
}

impl Operands {
    fn new(m: usize, k: usize, n: usize, pattern: Pattern) -> Self {
        // A fixed LCG: the values only need to be ordinary floats, not random.
        let mut state = 0x2545_f491_u32;
        let mut next = move || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let ld_b = match pattern {
            Pattern::InputGrad { ld } => ld.max(n),
            _ => n,
        };
        let a = (0..m * k).map(|_| next()).collect();
        let b = (0..k * ld_b).map(|_| next()).collect();
        let (rsa, csa, rsb, csb, beta) = match pattern {
            Pattern::Forward => (k, 1, 1, k, 0.0),
            Pattern::WeightGrad => (1, m, n, 1, 1.0),
            Pattern::InputGrad { ld } => (k, 1, ld, 1, 0.0),
        };
        Operands {
            m,
            k,
            n,
            a,
            b,
            c: vec![0.0; m * n],
            rsa,
            csa,
            rsb,
            csb,
            beta,
        }
    }

    fn matrixmultiply(&mut self) {
        // SAFETY: A is m×k with strides (rsa, csa) inside `a` (m·k elements, row-major or
        // its transpose); B is k×n with strides (rsb, csb) inside `b` (k·max(ld, n)
        // elements); C is a dense m×n row-major buffer of its own.
        unsafe {
            matrixmultiply::sgemm(
                self.m,
                self.k,
                self.n,
                1.0,
                self.a.as_ptr(),
                self.rsa as isize,
                self.csa as isize,
                self.b.as_ptr(),
                self.rsb as isize,
                self.csb as isize,
                self.beta,
                self.c.as_mut_ptr(),
                self.n as isize,
                1,
            );
        }
        black_box(&mut self.c);
    }

    fn gemm(&mut self) {
        // SAFETY: as in `matrixmultiply`; `gemm` takes column strides before row strides
        // and computes dst ← alpha·dst + beta·lhs·rhs (dst not read when read_dst is false).
        unsafe {
            gemm::gemm(
                self.m,
                self.n,
                self.k,
                self.c.as_mut_ptr(),
                1,
                self.n as isize,
                self.beta != 0.0,
                self.a.as_ptr(),
                self.csa as isize,
                self.rsa as isize,
                self.b.as_ptr(),
                self.csb as isize,
                self.rsb as isize,
                self.beta,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        black_box(&mut self.c);
    }
}

/// The layouts one call of `work` allocates (after a warm-up call, so that one-time
/// thread-local setup is not counted).
fn allocations(mut work: impl FnMut()) -> Vec<Layout> {
    work();
    SEEN.with(|s| s.borrow_mut().clear());
    RECORDING.store(true, Ordering::SeqCst);
    work();
    RECORDING.store(false, Ordering::SeqCst);
    SEEN.with(|s| s.borrow().clone())
}

/// Allocates and frees `layouts` as one call did (all live at once), touching one byte
/// per allocation so that a lazily mapped block is really obtained.
fn replay(layouts: &[Layout], ptrs: &mut Vec<*mut u8>) {
    ptrs.clear();
    for &l in layouts {
        // SAFETY: every recorded layout came from a real allocation, so it is non-zero
        // sized and valid; each pointer is freed below with its own layout.
        let p = unsafe { std::alloc::alloc(l) };
        assert!(!p.is_null(), "allocation failed");
        // SAFETY: p points to at least one byte of a fresh allocation.
        unsafe { p.write_volatile(1) };
        ptrs.push(p);
    }
    for (&p, &l) in ptrs.iter().zip(layouts) {
        // SAFETY: allocated above with this layout, freed once.
        unsafe { std::alloc::dealloc(p, l) };
    }
}

/// A piece of work timed in chunks; `best` is the fastest chunk's time per call.
struct Timer {
    reps: usize,
    best: f64,
}

impl Timer {
    fn new(work: &mut dyn FnMut(), chunk: Duration) -> Self {
        let start = Instant::now();
        let mut calls = 0usize;
        while start.elapsed() < chunk / 2 || calls < 3 {
            work();
            calls += 1;
        }
        let per_call = start.elapsed().as_secs_f64() / calls as f64;
        Timer {
            reps: ((chunk.as_secs_f64() / per_call) as usize).max(1),
            best: f64::INFINITY,
        }
    }

    fn chunk(&mut self, work: &mut dyn FnMut()) {
        let t = Instant::now();
        for _ in 0..self.reps {
            work();
        }
        self.best = self.best.min(t.elapsed().as_secs_f64() / self.reps as f64);
    }
}

// Short chunks, many rounds: on a loaded machine a chunk that runs between two preemptions
// is what the minimum finds, and a short one is likelier to fit.
const ROUNDS: usize = 100;
const CHUNK: Duration = Duration::from_millis(2);

fn main() {
    // `cargo bench` passes `--bench`; a filter argument selects rows by their label.
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with("--"));
    println!(
        "{:>13} {:<12} {:>4} {:>9} {:>9} {:>7} {:>14} {:>14} {:>9} {:>9}",
        "m×k×n",
        "pattern",
        "per",
        "mm GF/s",
        "gemm GF/s",
        "gemm/mm",
        "mm allocs/KiB",
        "gemm allocs/KiB",
        "mm alloc",
        "gemm alloc"
    );
    let (mut total_mm, mut total_gemm, mut total_flops) = (0.0, 0.0, 0.0);
    let mut ptrs = Vec::with_capacity(64);
    for (m, k, n, pattern, per) in PRODUCTS {
        let label = format!("{m}x{k}x{n} {pattern:?}");
        if filter.as_ref().is_some_and(|f| !label.contains(f.as_str())) {
            continue;
        }
        let mut ops = Operands::new(m, k, n, pattern);
        // Both candidates must compute the same product (to rounding) from the same C.
        ops.c.fill(0.25);
        ops.matrixmultiply();
        let want = std::mem::replace(&mut ops.c, vec![0.25; m * n]);
        ops.gemm();
        let diff = want
            .iter()
            .zip(&ops.c)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "{label}: candidates differ by {diff}");
        let mm_allocs = allocations(|| ops.matrixmultiply());
        let gemm_allocs = allocations(|| ops.gemm());
        // The candidates and the allocation replays share `ops`/`ptrs`, so each timed
        // closure is rebuilt per chunk rather than held across the round-robin.
        let t0 = Timer::new(&mut || ops.matrixmultiply(), CHUNK);
        let t1 = Timer::new(&mut || ops.gemm(), CHUNK);
        let t2 = Timer::new(&mut || replay(&mm_allocs, &mut ptrs), CHUNK);
        let t3 = Timer::new(&mut || replay(&gemm_allocs, &mut ptrs), CHUNK);
        let mut timers = [t0, t1, t2, t3];
        for _ in 0..ROUNDS {
            timers[0].chunk(&mut || ops.matrixmultiply());
            timers[1].chunk(&mut || ops.gemm());
            timers[2].chunk(&mut || replay(&mm_allocs, &mut ptrs));
            timers[3].chunk(&mut || replay(&gemm_allocs, &mut ptrs));
        }
        let flops = 2.0 * (m * k * n) as f64;
        let gf = |t: &Timer| flops / t.best / 1e9;
        let kib = |l: &[Layout]| l.iter().map(Layout::size).sum::<usize>() as f64 / 1024.0;
        println!(
            "{:>13} {:<12} {:>4} {:>9.1} {:>9.1} {:>7.2} {:>8}/{:<5.0} {:>8}/{:<5.0} {:>6.2} µs {:>6.2} µs",
            format!("{m}×{k}×{n}"),
            match pattern {
                Pattern::InputGrad { ld } => format!("InputGrad{ld}"),
                p => format!("{p:?}"),
            },
            per,
            gf(&timers[0]),
            gf(&timers[1]),
            timers[0].best / timers[1].best,
            mm_allocs.len(),
            kib(&mm_allocs),
            gemm_allocs.len(),
            kib(&gemm_allocs),
            timers[2].best * 1e6,
            timers[3].best * 1e6,
        );
        total_mm += per as f64 * timers[0].best;
        total_gemm += per as f64 * timers[1].best;
        total_flops += per as f64 * flops;
    }
    if total_flops > 0.0 {
        println!(
            "one update's products: matrixmultiply {:.0} µs ({:.1} GFLOP/s), gemm {:.0} µs \
             ({:.1} GFLOP/s), gemm/mm speed-up {:.2}",
            total_mm * 1e6,
            total_flops / total_mm / 1e9,
            total_gemm * 1e6,
            total_flops / total_gemm / 1e9,
            total_mm / total_gemm
        );
    }
}

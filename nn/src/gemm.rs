//! Bounds-checked wrapper around `matrixmultiply::sgemm`, the only `unsafe` in the crate.
//!
//! Transposes are expressed through strides, never materialised: `matrixmultiply` packs
//! both operands into its own blocks anyway, so a strided view costs nothing extra.

use std::sync::atomic::{AtomicU64, Ordering};

/// A read-only strided matrix over a slice: element (r, c) is `data[r * rs + c * cs]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// A strided view; panics if any element would lie outside `data` (an internal bug,
    /// never user input: callers check user-facing lengths first).
    pub(crate) fn new(data: &'a [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        assert!(
            fits(data.len(), rows, cols, rs, cs),
            "matrix view {rows}x{cols} (strides {rs}, {cs}) outside a slice of {}",
            data.len()
        );
        View {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }

    /// A dense row-major `rows × cols` matrix.
    pub(crate) fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self::new(data, rows, cols, cols, 1)
    }

    /// Rows `..r` and `r..` as two views (`0 < r < rows`).
    fn split_rows(self, r: usize) -> (Self, Self) {
        let (rows, cols, rs, cs) = (self.rows, self.cols, self.rs, self.cs);
        (
            View::new(self.data, r, cols, rs, cs),
            View::new(&self.data[r * rs..], rows - r, cols, rs, cs),
        )
    }

    /// The transpose, by swapping strides.
    pub(crate) fn t(self) -> Self {
        View {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
}

fn fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    if rows == 0 || cols == 0 {
        return true;
    }
    let last = (rows - 1)
        .checked_mul(rs)
        .and_then(|r| (cols - 1).checked_mul(cs).and_then(|c| r.checked_add(c)));
    matches!(last, Some(i) if i < len && isize::try_from(rs).is_ok() && isize::try_from(cs).is_ok())
}

/// `c ← alpha · a · b + beta · c`, with `c` dense row-major `a.rows × b.cols`
/// (only the first `a.rows · b.cols` elements of `c` are touched; with `beta == 0` their
/// old contents are ignored, NaN included).
pub(crate) fn gemm(alpha: f32, a: View<'_>, b: View<'_>, beta: f32, c: &mut [f32]) {
    let n = b.cols;
    gemm_rows(alpha, a, b, beta, c, n);
}

/// As [`gemm`], with row `i` of `c` at `c[i * ldc..][..b.cols]` (`ldc ≥ b.cols`): a block of
/// columns of a wider row-major matrix. Elements between the rows are left alone.
pub(crate) fn gemm_rows(
    alpha: f32,
    a: View<'_>,
    b: View<'_>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) {
    assert_eq!(a.cols, b.rows, "inner dimensions differ");
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if m == 0 || n == 0 {
        return;
    }
    assert!(ldc >= n, "row stride {ldc} of c below its {n} columns");
    let c = &mut c[..(m - 1) * ldc + n];
    if k == 0 {
        // matrixmultiply handles k = 0, but spelling it out keeps beta = 0 exact.
        c.chunks_mut(ldc).for_each(|row| scale(&mut row[..n], beta));
        return;
    }
    // Products with a dimension of 1 (a critic's single output) are matrix-vector or outer
    // products: sgemm would spend more time packing than multiplying. (Written for a dense
    // `c`; a column block takes sgemm.)
    let dense = ldc == n;
    if dense && n == 1 && a.cs == 1 && b.rs == 1 {
        let bv = &b.data[..k];
        for (i, ci) in c.iter_mut().enumerate() {
            let d = dot(&a.data[i * a.rs..i * a.rs + k], bv);
            *ci = alpha * d + if beta == 0.0 { 0.0 } else { beta * *ci };
        }
        return;
    }
    if dense && m == 1 && b.cs == 1 {
        scale(c, beta);
        for kk in 0..k {
            let ak = alpha * a.data[kk * a.cs];
            let row = &b.data[kk * b.rs..kk * b.rs + n];
            for (cj, bj) in c.iter_mut().zip(row) {
                *cj += ak * bj;
            }
        }
        return;
    }
    if dense && k == 1 && b.cs == 1 {
        let row = &b.data[..n];
        for (i, ci) in c.chunks_exact_mut(n).enumerate() {
            let ai = alpha * a.data[i * a.rs];
            if beta == 0.0 {
                for (cj, bj) in ci.iter_mut().zip(row) {
                    *cj = ai * bj;
                }
            } else {
                for (cj, bj) in ci.iter_mut().zip(row) {
                    *cj = ai * bj + beta * *cj;
                }
            }
        }
        return;
    }
    if m >= 2 * SPLIT_ROWS_MULTIPLE && m * k * n >= SPLIT_MIN_MACS && on_pool_of_two_or_more() {
        // The rows of `c` in two blocks, one per thread. Every element of `c` is the same
        // sum over k in the same order whichever block it is in (sgemm's blocking over k
        // depends on k alone), so the split changes the time, never the bits.
        let top = (m / 2).next_multiple_of(SPLIT_ROWS_MULTIPLE);
        let (c_top, c_bottom) = c.split_at_mut(top * ldc);
        let c_top = &mut c_top[..(top - 1) * ldc + n];
        let (a_top, a_bottom) = a.split_rows(top);
        SPLIT_PRODUCTS.fetch_add(1, Ordering::Relaxed);
        rayon::join(
            || sgemm(alpha, a_top, b, beta, c_top, ldc),
            || sgemm(alpha, a_bottom, b, beta, c_bottom, ldc),
        );
        return;
    }
    sgemm(alpha, a, b, beta, c, ldc);
}

/// Products of at least this many multiply-adds are split over two threads (about 25 µs of
/// work at this crate's sgemm rate, against a few µs for a rayon `join`); the update's
/// 256-wide layers have 4 to 26 million.
const SPLIT_MIN_MACS: usize = 1 << 20;

/// Products split over two threads by this process so far ([`split_products`]).
static SPLIT_PRODUCTS: AtomicU64 = AtomicU64::new(0);

/// How many matrix products this process has split over two threads: tests and benchmarks
/// read it to show that the two-thread path ran.
pub fn split_products() -> u64 {
    SPLIT_PRODUCTS.load(Ordering::Relaxed)
}

/// Row blocks are cut at a multiple of sgemm's widest micro-kernel tile.
const SPLIT_ROWS_MULTIPLE: usize = 16;

/// Whether this thread is a worker of a rayon pool with a second thread to share with: where
/// this crate's products, Adam steps and Polyak averages, and the agents' parallel sections,
/// split their work. Asked in this order so that a thread outside every pool never starts
/// rayon's global pool.
pub fn on_pool_of_two_or_more() -> bool {
    rayon::current_thread_index().is_some() && rayon::current_num_threads() > 1
}

/// `matrixmultiply::sgemm` over checked views, `c` row-major `a.rows × b.cols` with row
/// stride `ldc`.
fn sgemm(alpha: f32, a: View<'_>, b: View<'_>, beta: f32, c: &mut [f32], ldc: usize) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(m > 0 && n > 0 && ldc >= n && isize::try_from(ldc).is_ok());
    assert_eq!(
        c.len(),
        (m - 1) * ldc + n,
        "c is no {m}x{n} block of stride {ldc}"
    );
    // SAFETY: `View::new` checked that every (row, col) index of `a` and `b` lies inside its
    // slice and that the strides fit in isize; `c` holds exactly (m − 1)·ldc + n elements,
    // addressed row-major with strides (ldc, 1), ldc ≥ n and in isize (asserted above), which
    // do not alias. The slices stay borrowed for the duration of the call, and `c` is
    // borrowed mutably, so it cannot overlap `a` or `b`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            alpha,
            a.data.as_ptr(),
            a.rs as isize,
            a.cs as isize,
            b.data.as_ptr(),
            b.rs as isize,
            b.cs as isize,
            beta,
            c.as_mut_ptr(),
            ldc as isize,
            1,
        );
    }
}

/// `c ← beta · c`, with beta = 0 overwriting (NaN included).
fn scale(c: &mut [f32], beta: f32) {
    if beta == 0.0 {
        c.fill(0.0);
    } else if beta != 1.0 {
        c.iter_mut().for_each(|x| *x *= beta);
    }
}

/// Dot product with eight independent accumulators, so the compiler can vectorise it.
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &View<'_>, b: &View<'_>) -> Vec<f32> {
        let mut out = vec![0.0; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                let mut s = 0.0f64;
                for k in 0..a.cols {
                    s += f64::from(a.data[i * a.rs + k * a.cs])
                        * f64::from(b.data[k * b.rs + j * b.cs]);
                }
                out[i * b.cols + j] = s as f32;
            }
        }
        out
    }

    #[test]
    fn strided_products_match_naive_loops() {
        let a: Vec<f32> = (0..35).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..42).map(|i| (i as f32 * 0.11).cos()).collect();
        // a as 5×7, b as 7×6, and b's transpose read from b stored as 6×7.
        let cases = [
            (View::row_major(&a, 5, 7), View::row_major(&b, 7, 6)),
            (View::row_major(&a, 5, 7), View::row_major(&b, 6, 7).t()),
            (View::row_major(&a, 7, 5).t(), View::row_major(&b, 7, 6)),
            // A column block: columns 2..5 of b stored as 7×6.
            (View::row_major(&a, 5, 7), View::new(&b[2..], 7, 3, 6, 1)),
            // The dimension-1 shortcuts: matrix-vector, vector-matrix, outer product,
            // each also with strides that must take the general path.
            (View::row_major(&a, 5, 7), View::row_major(&b, 7, 1)),
            (View::row_major(&a, 5, 7), View::new(&b, 7, 1, 2, 1)),
            (
                View::row_major(&a, 7, 5).t(),
                View::row_major(&b[..7], 1, 7).t(),
            ),
            (View::row_major(&a, 1, 7), View::row_major(&b, 7, 6)),
            (View::row_major(&a, 7, 1).t(), View::row_major(&b, 7, 6)),
            (View::new(&a, 1, 7, 7, 2), View::row_major(&b, 7, 6).t().t()),
            (View::row_major(&a, 5, 1), View::row_major(&b, 1, 6)),
            (View::new(&a, 5, 1, 3, 1), View::new(&b[3..], 1, 6, 6, 1)),
            (View::row_major(&a, 5, 1), View::row_major(&b, 6, 1).t()),
        ];
        for (va, vb) in cases {
            let want = naive(&va, &vb);
            let mut got = vec![f32::NAN; want.len()];
            gemm(1.0, va, vb, 0.0, &mut got);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() < 1e-5, "{g} vs {w}");
            }
            // beta = 1 accumulates.
            gemm(1.0, va, vb, 1.0, &mut got);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - 2.0 * w).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn a_column_block_of_c_gets_the_bits_of_a_dense_c_and_nothing_else_changes() {
        // deltaᵀ x on columns 3..7 of x (8 wide), into columns 3..7 of an 8-wide C, as the
        // first layer's weight gradient beside pinned inputs; also split over two threads.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("a pool of two threads");
        let (rows, batch, width, first, cols) = (64, 4096, 8, 3, 4);
        let delta: Vec<f32> = (0..batch * rows).map(|i| (i as f32 * 0.37).sin()).collect();
        let x: Vec<f32> = (0..batch * width)
            .map(|i| (i as f32 * 0.11).cos())
            .collect();
        let a = View::row_major(&delta, batch, rows).t();
        let b = View::new(&x[first..], batch, cols, width, 1);
        let start: Vec<f32> = (0..rows * width).map(|i| i as f32).collect();
        let mut dense: Vec<f32> = start
            .chunks_exact(width)
            .flat_map(|r| r[first..first + cols].to_vec())
            .collect();
        gemm(1.0, a, b, 1.0, &mut dense);
        for threads in [false, true] {
            let mut block = start.clone();
            let before = split_products();
            let mut run = || gemm_rows(1.0, a, b, 1.0, &mut block[first..], width);
            if threads {
                pool.install(run);
                assert!(split_products() > before, "the block was not split");
            } else {
                run();
            }
            for (r, (row, row0)) in block
                .chunks_exact(width)
                .zip(start.chunks_exact(width))
                .enumerate()
            {
                for c in 0..width {
                    let want = if (first..first + cols).contains(&c) {
                        dense[r * cols + c - first]
                    } else {
                        row0[c]
                    };
                    assert_eq!(
                        row[c].to_bits(),
                        want.to_bits(),
                        "({r}, {c}), threads {threads}"
                    );
                }
            }
        }
    }

    #[test]
    fn products_split_over_two_threads_have_the_bits_of_one() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("a pool of two threads");
        let values = |n: usize, f: f32| -> Vec<f32> {
            (0..n)
                .map(|i| ((i as f32 * f).sin() * 3.0).fract())
                .collect()
        };
        // The update's shapes: x Wᵀ (batch 256, north-linac critic input 394), deltaᵀ x
        // (a transposed, k = batch), delta W and its column block (b strided), rows that
        // are no multiple of the tile (197).
        let (x, w, delta) = (
            values(256 * 394, 0.37),
            values(256 * 394, 0.11),
            values(256 * 256, 0.23),
        );
        let cases = [
            (
                View::row_major(&x, 256, 394),
                View::row_major(&w, 256, 394).t(),
                1.0,
                0.0,
            ),
            (
                View::row_major(&delta, 256, 256).t(),
                View::row_major(&x, 256, 394),
                1.0,
                1.0,
            ),
            (
                View::row_major(&delta, 256, 256),
                View::row_major(&w, 256, 394),
                0.5,
                0.0,
            ),
            (
                View::row_major(&delta, 256, 256),
                View::new(&w[197..], 256, 197, 394, 1),
                1.0,
                0.0,
            ),
            (
                View::row_major(&x, 197, 256),
                View::row_major(&w, 256, 256).t(),
                1.0,
                1.0,
            ),
        ];
        for (i, (a, b, alpha, beta)) in cases.into_iter().enumerate() {
            let start = values(a.rows * b.cols, 0.07);
            let mut one = start.clone();
            gemm(alpha, a, b, beta, &mut one);
            let mut two = start.clone();
            let before = split_products();
            pool.install(|| gemm(alpha, a, b, beta, &mut two));
            assert!(split_products() > before, "case {i} was not split");
            let differ = one
                .iter()
                .zip(&two)
                .filter(|(p, q)| p.to_bits() != q.to_bits())
                .count();
            assert_eq!(differ, 0, "case {i}: {differ} elements differ");
            let want = naive(&a, &b);
            for ((g, w), s) in one.iter().zip(&want).zip(&start) {
                assert!(
                    (g - (alpha * w + beta * s)).abs() < 1e-3,
                    "case {i}: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn views_outside_their_slice_are_refused() {
        assert!(!fits(10, 3, 4, 4, 1));
        assert!(fits(12, 3, 4, 4, 1));
        assert!(fits(0, 0, 4, 4, 1));
        assert!(!fits(usize::MAX, 3, 3, usize::MAX / 2, 1));
    }
}

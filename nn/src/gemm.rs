//! Bounds-checked wrapper around `matrixmultiply::sgemm`, the only `unsafe` in the crate.
//!
//! Transposes are expressed through strides, never materialised: `matrixmultiply` packs
//! both operands into its own blocks anyway, so a strided view costs nothing extra.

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
    assert_eq!(a.cols, b.rows, "inner dimensions differ");
    let (m, k, n) = (a.rows, a.cols, b.cols);
    let c = &mut c[..m * n];
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // matrixmultiply handles k = 0, but spelling it out keeps beta = 0 exact.
        scale(c, beta);
        return;
    }
    // Products with a dimension of 1 (a critic's single output) are matrix-vector or outer
    // products: sgemm would spend more time packing than multiplying.
    if n == 1 && a.cs == 1 && b.rs == 1 {
        let bv = &b.data[..k];
        for (i, ci) in c.iter_mut().enumerate() {
            let d = dot(&a.data[i * a.rs..i * a.rs + k], bv);
            *ci = alpha * d + if beta == 0.0 { 0.0 } else { beta * *ci };
        }
        return;
    }
    if m == 1 && b.cs == 1 {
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
    if k == 1 && b.cs == 1 {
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
    // SAFETY: `View::new` checked that every (row, col) index of `a` and `b` lies inside its
    // slice and that the strides fit in isize; `c` holds exactly m·n elements addressed
    // row-major with strides (n, 1), which do not alias. The slices stay borrowed for the
    // duration of the call, and `c` is borrowed mutably, so it cannot overlap `a` or `b`.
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
            n as isize,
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
    fn views_outside_their_slice_are_refused() {
        assert!(!fits(10, 3, 4, 4, 1));
        assert!(fits(12, 3, 4, 4, 1));
        assert!(fits(0, 0, 4, 4, 1));
        assert!(!fits(usize::MAX, 3, 3, usize::MAX / 2, 1));
    }
}

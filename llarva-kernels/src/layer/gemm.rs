//! Strided matrix products on `gemm`: a [`Mat`] view reads a transposed or strided operand
//! in place, and [`matmul`] is the crate's one `unsafe` call, its shapes checked against the
//! slices first. It allocates nothing and picks no kernel of its own (`gemm` does, per CPU).
use gemm::Parallelism;

/// A strided view of a matrix: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) rows: usize,
    pub(crate) cols: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl<'a> Mat<'a> {
    /// A row-major `rows x cols` matrix.
    pub(crate) fn rows(data: &'a [f32], rows: usize, cols: usize) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// A `rows x cols` block of a row-major matrix of row stride `rs`, from `data`'s start.
    pub(crate) fn block(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            rs,
            cs: 1,
        }
    }

    /// The transpose (no copy).
    pub(crate) fn t(self) -> Mat<'a> {
        Mat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    pub(crate) fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst = a b` (or `dst += a b` with `accumulate`), `dst` row-major with row stride `dst_rs`.
///
/// The crate's only `unsafe`: `gemm` takes raw pointers and strides, which lets every product
/// read transposed and strided operands in place; the shapes are checked against the slices
/// first, and a mismatch panics (a bug of this module, never of the input).
#[allow(unsafe_code)]
pub(crate) fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    a: Mat,
    b: Mat,
    accumulate: bool,
    parallelism: Parallelism,
) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k
            && a.fits()
            && b.fits()
            && (m == 0 || n == 0 || (m - 1) * dst_rs + n <= dst.len()),
        "decoder layer: matmul of {}x{} by {}x{} does not fit",
        a.rows,
        a.cols,
        b.rows,
        b.cols
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for row in dst.chunks_mut(dst_rs).take(m) {
                row[..n].iter_mut().for_each(|v| *v = 0.0);
            }
        }
        return;
    }
    // SAFETY: the assertion above keeps every element gemm reads (`a`, `b`) or writes (`dst`:
    // `m` rows of `n` at stride `dst_rs`) inside its slice; `dst` is borrowed mutably, so it
    // aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

pub(crate) fn threads() -> Parallelism {
    match candle_core::utils::get_num_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

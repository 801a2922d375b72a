//! The blocked single-threaded GEMM on the `gemm` crate's kernels that the
//! im2col and Winograd lowerings run their products on.

/// `dst[m×n] (+)= a[m×k] · b[k×n]`, row-major `dst` (row stride `ldd`) and `b`
/// (row stride `ldb`), `a` with strides `(a_rs, a_cs)`, on the calling
/// thread (callers split the work).
///
/// The sum over `k` runs in blocks of at most [`GEMM_KC`], each one call of
/// the `gemm` crate, so the blocking of the sum does not depend on `m` and
/// `n`: the crate runs products of at most 64×64 in K blocks of 512, and
/// larger ones with K split evenly into blocks no longer than a size it
/// derives from the L1 cache and never sets below 512, so a K of at most
/// 512 is one block on either path. The blocks are the crate's own even
/// split where its block is 512 (a 32 KB, 8-way L1 data cache, as on Zen
/// 3), so there a large product keeps the bits it had as one call.
///
/// Within a block, a narrow band of columns of a row-major `b` gives the
/// same bits as the same columns of the whole product, and so do rows
/// split at multiples of [`ROW_BLOCK`] ([`row_part`]); other splits need
/// not (a single row runs as a matrix-vector product, and the columns of
/// a transposed `b` ([`sgemm_strided`]) round with the product's width).
///
/// # Safety
/// The pointers must cover the described matrices.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    ldd: usize,
    accumulate: bool,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    ldb: usize,
) {
    // SAFETY: the same contract.
    unsafe { sgemm_strided(m, n, k, dst, ldd, accumulate, a, a_rs, a_cs, b, ldb, 1) }
}

/// [`sgemm`] with `b` at strides `(b_rs, b_cs)` (a transposed `b` has a
/// column stride other than 1), the same blocking over `k`.
///
/// # Safety
/// The pointers must cover the described matrices.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_strided(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    ldd: usize,
    accumulate: bool,
    a: *const f32,
    a_rs: usize,
    a_cs: usize,
    b: *const f32,
    b_rs: usize,
    b_cs: usize,
) {
    // SAFETY: the caller upholds this function's `# Safety` contract,
    // which is what every pointer access and intrinsic below relies on.
    unsafe {
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            // An empty sum: the GEMM engine might not touch `dst`.
            if !accumulate {
                for i in 0..m {
                    std::ptr::write_bytes(dst.add(i * ldd), 0, n);
                }
            }
            return;
        }
        let kc = k.div_ceil(k.div_ceil(GEMM_KC));
        let mut k0 = 0;
        while k0 < k {
            let kb = kc.min(k - k0);
            // Blocks after the first add to the sum so far.
            let acc = accumulate || k0 > 0;
            gemm::gemm(
                m,
                n,
                kb,
                dst,
                1,
                ldd as isize,
                acc,
                a.add(k0 * a_cs),
                a_cs as isize,
                a_rs as isize,
                b.add(k0 * b_rs),
                b_cs as isize,
                b_rs as isize,
                if acc { 1.0 } else { 0.0 },
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
            k0 += kb;
        }
    }
}

/// The longest sum [`sgemm`] hands to the `gemm` crate in one call.
const GEMM_KC: usize = 512;

/// Rows `[lo, hi)` of part `i` of `parts` over `m` rows, split at multiples
/// of 16 (the `gemm` kernels' row block). A GEMM's rows come out the same
/// whatever rows run with them in one call only when the calls split at
/// such multiples (a single row runs as a matrix-vector product, and odd
/// edges round differently); its columns do not. So work split this way
/// keeps its bits whatever the number of threads.
pub(crate) fn row_part(i: usize, parts: usize, m: usize) -> (usize, usize) {
    let blocks = m.div_ceil(ROW_BLOCK);
    let (a, b) = (i * blocks / parts, (i + 1) * blocks / parts);
    ((a * ROW_BLOCK).min(m), (b * ROW_BLOCK).min(m))
}

/// See [`row_part`].
pub(crate) const ROW_BLOCK: usize = 16;

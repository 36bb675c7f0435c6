//! Single-precision matrix products for the CPU twin of `shaders/vit.wgsl`: packed kernels for
//! AVX-512 and for AVX2 with FMA where the CPU has them, `matrixmultiply`'s elsewhere.
//!
//! `matrixmultiply` stops at 8-wide AVX2 FMAs, half of what an AVX-512 core does per cycle; the
//! ViT's products are nearly all of its time, so on such a CPU it ran 1.8× behind PyTorch
//! (ViT-S/14, 4 views of 336 × 448, 2 threads). The kernels here share the classic packed layout
//! (Goto's): B in panels of a kernel's columns over [`KC`] rows, packed once; A in panels of a
//! kernel's rows, packed per call. AVX-512: a 12 × 32 register tile of 24 zmm accumulators.
//! AVX2: a 6 × 16 tile of 12 ymm accumulators over 16-column panels, each (16 KiB, its rows
//! contiguous so it spans every L1 set) run against every A panel while it is in a 32 KiB L1 (a
//! CPU without AVX-512, such as AMD's Zen 3, otherwise ran `matrixmultiply`'s).
/// Depth of a packed block: a 32-column panel of it is 32 KiB, an L1's worth.
const KC: usize = 256;
/// The AVX-512 kernel's register tile (rows, columns): its A and B panels' widths.
const AVX512_TILE: (usize, usize) = (12, 32);
/// The AVX2 kernel's register tile (rows, columns).
const AVX2_TILE: (usize, usize) = (6, 16);

/// Whether this CPU has AVX-512F.
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether this CPU has AVX2 and FMA.
fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A packed matrix kernel, and the build of the elementwise loops beside it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kernel {
    /// 12 × 32 tiles of zmm FMAs.
    Avx512,
    /// 6 × 16 tiles of ymm FMAs.
    Avx2,
}

impl Kernel {
    /// Columns of its packed panels (its register tile's).
    fn panel(self) -> usize {
        match self {
            Self::Avx512 => AVX512_TILE.1,
            Self::Avx2 => AVX2_TILE.1,
        }
    }
}

/// The widest packed kernel this CPU runs, if any.
pub(super) fn detected() -> Option<Kernel> {
    if avx512() {
        Some(Kernel::Avx512)
    } else if avx2() {
        Some(Kernel::Avx2)
    } else {
        None
    }
}

/// The right operand of products run many times (a `Linear` weight, packed once at load; a
/// head's keys or values, packed once per block for every row task): `k × n`, in [`KC`]-deep
/// blocks of panels of the kernel's columns, zero-padded, for a packed kernel; on other CPUs a dense
/// row-major copy for `matrixmultiply`.
#[derive(Debug, Clone)]
pub(super) struct PackedWeight {
    k: usize,
    n: usize,
    /// The kernel the panels are for (`None`: the dense copy).
    kernel: Option<Kernel>,
    data: Vec<f32>,
}

impl PackedWeight {
    /// Packs an `n × k` row-major weight, used as its transpose (PyTorch's `Linear`).
    pub(super) fn new(w: &[f32], n: usize, k: usize) -> Self {
        Self::new_for(w, n, k, detected())
    }

    /// [`Self::new`] for a packed kernel or (`None`) for `matrixmultiply`.
    fn new_for(w: &[f32], n: usize, k: usize, kernel: Option<Kernel>) -> Self {
        assert_eq!(w.len(), n * k, "packed weight: shape");
        Self::strided_for(w, k, n, 1, k, 1.0, kernel)
    }

    /// Packs `scale · B`, `B[p][j] = b[p·rsb + j·csb]` for `k × n`.
    pub(super) fn from_strided(b: &[f32], k: usize, n: usize, rsb: usize, csb: usize, scale: f32) -> Self {
        Self::strided_for(b, k, n, rsb, csb, scale, detected())
    }

    /// [`Self::from_strided`] for a packed kernel or (`None`) for `matrixmultiply`.
    fn strided_for(b: &[f32], k: usize, n: usize, rsb: usize, csb: usize, scale: f32, kernel: Option<Kernel>) -> Self {
        assert!(k == 0 || n == 0 || (k - 1) * rsb + (n - 1) * csb < b.len(), "packed operand: out of range");
        let Some(kernel) = kernel else {
            let mut dense = vec![0f32; k * n];
            for p in 0..k {
                for j in 0..n {
                    dense[p * n + j] = scale * b[p * rsb + j * csb];
                }
            }
            return Self { k, n, kernel: None, data: dense };
        };
        Self::pack(b, k, n, rsb, csb, scale, kernel)
    }

    fn pack(b: &[f32], k: usize, n: usize, rsb: usize, csb: usize, scale: f32, kernel: Kernel) -> Self {
        let nr = kernel.panel();
        let np = n.div_ceil(nr);
        let mut data = vec![0f32; k * np * nr];
        let mut at = 0;
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            for jp in 0..np {
                let panel = &mut data[at..at + kc * nr];
                let real = nr.min(n - jp * nr);
                if csb == 1 {
                    // Rows of B are contiguous (a head's values): copy row pieces.
                    for p in 0..kc {
                        let src = &b[(pc + p) * rsb + jp * nr..][..real];
                        panel[p * nr..p * nr + real].iter_mut().zip(src).for_each(|(o, &v)| *o = scale * v);
                    }
                } else {
                    for j in 0..real {
                        let col = (jp * nr + j) * csb;
                        for p in 0..kc {
                            panel[p * nr + j] = scale * b[(pc + p) * rsb + col];
                        }
                    }
                }
                at += kc * nr;
            }
        }
        Self { k, n, kernel: Some(kernel), data }
    }
}

/// What a product does with its output `c`.
#[derive(Debug, Clone, Copy)]
pub(super) enum Out<'a> {
    /// `c = a · B`: `c`'s old values are never read, so it needs no zeroing pass first
    /// (attention's scores, a head's output columns).
    Set,
    /// A `Linear`'s `c = bias + a · B` (`bias` one value per column): the first depth block
    /// writes `bias + a·B` into each tile, instead of a pass filling the output with the bias
    /// first (the same additions in the same order, so the same numbers).
    Bias(&'a [f32]),
}

/// How a tile's first depth block meets C (the other blocks add).
#[derive(Debug, Clone, Copy)]
enum Init {
    Add,
    Set,
    /// `bias + tile`, the bias at the tile's first column.
    Bias(*const f32),
}

/// `c (m × n) ⟵ a (m × k) · B` as `out` says, with `a`'s rows `rsa` apart and `c`'s rows `rsc`
/// apart (both unit column stride): a head's queries inside the fused qkv rows, its output
/// columns inside the block's.
pub(super) fn matmul(a: &[f32], rsa: usize, m: usize, w: &PackedWeight, c: &mut [f32], rsc: usize, out: Out) {
    let (k, n) = (w.k, w.n);
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        (m - 1) * rsa + k <= a.len() && (m - 1) * rsc + n <= c.len() && k <= rsa.max(k) && n <= rsc,
        "matmul: shapes disagree"
    );
    let bias = match out {
        Out::Bias(bias) => {
            assert_eq!(bias.len(), n, "matmul: one bias per column");
            Some(bias)
        }
        Out::Set => None,
    };
    let Some(kernel) = w.kernel.filter(|_| k > 0) else {
        // matrixmultiply's product, or an empty sum (no depth block runs): the bias as a pass
        // over the rows first.
        if let Some(bias) = bias {
            c.chunks_mut(rsc).take(m).for_each(|row| row[..n].copy_from_slice(bias));
        } else {
            c.chunks_mut(rsc).take(m).for_each(|row| row[..n].fill(0.0));
        }
        if k > 0 {
            // SAFETY: a is m × k at row stride rsa, w.data k × n row-major (the dense copy:
            // no kernel), c m × n at row stride rsc; the extents were asserted above and c
            // does not overlap the others.
            unsafe {
                matrixmultiply::sgemm(
                    m,
                    k,
                    n,
                    1.0,
                    a.as_ptr(),
                    rsa as isize,
                    1,
                    w.data.as_ptr(),
                    n as isize,
                    1,
                    1.0,
                    c.as_mut_ptr(),
                    rsc as isize,
                    1,
                )
            };
        }
        return;
    };
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the panels were packed for this shape and for a kernel this CPU runs (its
    // features detected); a and c's extents were asserted above, the bias's length too.
    unsafe {
        match kernel {
            Kernel::Avx512 => avx512::matmul_packed(a, rsa, m, k, n, &w.data, c, rsc, out),
            Kernel::Avx2 => avx2::matmul_packed(a, rsa, m, k, n, &w.data, c, rsc, out),
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = kernel;
}

/// Goto's loop over packed panels, for either kernel (inlined into each kernel's build).
#[cfg(target_arch = "x86_64")]
mod driver {
    use super::{Init, Out, KC};

    thread_local! {
        /// Each thread's packed-A scratch, kept between calls.
        static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// `c ⟵ a · B` as `out` says, with B pre-packed ([`super::PackedWeight`]), A packed here in
    /// panels of `MR` rows, B in panels of `NR` columns; `tile(kc, a_panel, b_panel, c, rsc,
    /// rows, cols, init)` meets one `MR × NR` tile's product with the tile as `init` says. The
    /// first depth block meets C as `out` says (writes the product, or the bias plus the
    /// product), the others add.
    ///
    /// # Safety
    /// `packed` holds B's panels for `k × n`; `a` and `c` hold `m` rows at their strides;
    /// `tile` must stay inside the tile it is given.
    #[inline(always)]
    #[allow(clippy::too_many_arguments, reason = "two strided operands and their shapes")]
    pub(super) unsafe fn matmul_packed<const MR: usize, const NR: usize>(
        a: &[f32],
        rsa: usize,
        m: usize,
        k: usize,
        n: usize,
        packed: &[f32],
        c: &mut [f32],
        rsc: usize,
        out: Out,
        tile: impl Fn(usize, *const f32, *const f32, *mut f32, isize, usize, usize, Init),
    ) {
        let np = n.div_ceil(NR);
        let mp = m.div_ceil(MR);
        // Goto's order: the rows' A block (mp panels of kc × MR, L2-resident) packed once per
        // depth block, then each B panel (kc × NR: 32 KiB at 32 columns, 16 at 16; L1-resident)
        // against every A panel.
        let mut pa = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
        if pa.len() < mp * KC * MR {
            pa.resize(mp * KC * MR, 0.0);
        }
        let mut at = 0;
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            for ip in 0..mp {
                let panel = &mut pa[ip * kc * MR..(ip + 1) * kc * MR];
                let rows = MR.min(m - ip * MR);
                if rows == MR {
                    // MR row streams read in step, the panel written in order (a row at a
                    // time into its strided slots compiled to gathers and scatters).
                    let src: [&[f32]; MR] = std::array::from_fn(|r| &a[(ip * MR + r) * rsa + pc..][..kc]);
                    for (p, out) in panel.chunks_exact_mut(MR).enumerate() {
                        for (o, row) in out.iter_mut().zip(&src) {
                            *o = row[p];
                        }
                    }
                } else {
                    panel.fill(0.0);
                    for r in 0..rows {
                        for (p, &v) in a[(ip * MR + r) * rsa + pc..][..kc].iter().enumerate() {
                            panel[p * MR + r] = v;
                        }
                    }
                }
            }
            for jp in 0..np {
                let cols = NR.min(n - jp * NR);
                let init = match out {
                    _ if pc > 0 => Init::Add,
                    Out::Set => Init::Set,
                    // SAFETY: the bias has n values (asserted by the caller); jp·NR < n.
                    Out::Bias(bias) => Init::Bias(unsafe { bias.as_ptr().add(jp * NR) }),
                };
                for ip in 0..mp {
                    let rows = MR.min(m - ip * MR);
                    // SAFETY: A panel ip is kc × MR values, B panel jp of this block kc × NR at
                    // `at + jp·kc·NR`; the tile's real rows × cols lie in c (m × n).
                    unsafe {
                        tile(
                            kc,
                            pa.as_ptr().add(ip * kc * MR),
                            packed.as_ptr().add(at + jp * kc * NR),
                            c.as_mut_ptr().add(ip * MR * rsc + jp * NR),
                            rsc as isize,
                            rows,
                            cols,
                            init,
                        )
                    };
                }
            }
            at += kc * np * NR;
        }
        SCRATCH.with(|s| *s.borrow_mut() = pa);
    }

    /// Meets the real `rows × cols` of a `tile` of rows `nr` apart with `c` (row stride `rsc`)
    /// as `init` says: an edge tile's store, the same for every kernel.
    ///
    /// # Safety
    /// The tile's real part lies in the caller's C; a bias holds the tile's `cols` values.
    #[inline(always)]
    pub(super) unsafe fn store_edge(
        tile: &[f32],
        nr: usize,
        c: *mut f32,
        rsc: isize,
        rows: usize,
        cols: usize,
        init: Init,
    ) {
        for r in 0..rows {
            // SAFETY: row r of the real part is inside C.
            let dst = unsafe { std::slice::from_raw_parts_mut(c.offset(r as isize * rsc), cols) };
            let src = &tile[r * nr..r * nr + cols];
            match init {
                Init::Add => dst.iter_mut().zip(src).for_each(|(d, &v)| *d += v),
                Init::Set => dst.copy_from_slice(src),
                Init::Bias(bias) => {
                    // SAFETY: the bias holds the tile's cols values.
                    let bias = unsafe { std::slice::from_raw_parts(bias, cols) };
                    dst.iter_mut().zip(src).zip(bias).for_each(|((d, &v), &b)| *d = b + v);
                }
            }
        }
    }

    /// Stores a kernel's accumulators (`$acc`: `MR` rows of two vector registers, each half of
    /// the module's `NR` columns) into the tile at `$c` as `$init` says, with the module's
    /// vector load, add and store: a full tile straight from the registers, an edge tile through
    /// [`store_edge`]. Expanded inside each kernel, so it compiles with the kernel's features.
    macro_rules! store_tile {
        ($acc:expr, $c:expr, $rsc:expr, $rows:expr, $cols:expr, $init:expr, $load:ident, $add:ident, $store:ident) => {{
            const HALF: usize = NR / 2;
            if $rows == MR && $cols == NR {
                for (r, row) in $acc.iter().enumerate() {
                    let dst = $c.offset(r as isize * $rsc);
                    let (x, y) = match $init {
                        super::Init::Add => ($add($load(dst), row[0]), $add($load(dst.add(HALF)), row[1])),
                        super::Init::Set => (row[0], row[1]),
                        super::Init::Bias(b) => ($add($load(b), row[0]), $add($load(b.add(HALF)), row[1])),
                    };
                    $store(dst, x);
                    $store(dst.add(HALF), y);
                }
            } else {
                let mut tile = [0f32; MR * NR];
                for (r, row) in $acc.iter().enumerate() {
                    $store(tile.as_mut_ptr().add(r * NR), row[0]);
                    $store(tile.as_mut_ptr().add(r * NR + HALF), row[1]);
                }
                super::driver::store_edge(&tile, NR, $c, $rsc, $rows, $cols, $init);
            }
        }};
    }
    pub(super) use store_tile;

    /// A kernel module's `matmul_packed`: [`matmul_packed`] compiled with `$feature` (so the
    /// packing loops are too), its tiles by the module's `kernel` of `MR × NR`.
    macro_rules! entry {
        ($feature:literal) => {
            /// `c ⟵ a · B` as `out` says, with B pre-packed ([`super::PackedWeight`]).
            #[target_feature(enable = $feature)]
            #[allow(clippy::too_many_arguments, reason = "two strided operands and their shapes")]
            pub(super) unsafe fn matmul_packed(
                a: &[f32],
                rsa: usize,
                m: usize,
                k: usize,
                n: usize,
                packed: &[f32],
                c: &mut [f32],
                rsc: usize,
                out: super::Out,
            ) {
                // SAFETY: the caller's contract; the tile is this module's kernel, whose
                // features the caller detected.
                unsafe {
                    super::driver::matmul_packed::<MR, NR>(
                        a,
                        rsa,
                        m,
                        k,
                        n,
                        packed,
                        c,
                        rsc,
                        out,
                        |kc, pa, pb, c, rsc, rows, cols, init| kernel(kc, pa, pb, c, rsc, rows, cols, init),
                    )
                }
            }
        };
    }
    pub(super) use entry;
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// The register tile: 12 rows of two zmm registers.
    const MR: usize = super::AVX512_TILE.0;
    const NR: usize = super::AVX512_TILE.1;

    super::driver::entry!("avx512f");

    /// The packed panels' product met with the `MR × NR` tile at `c` (row stride `rsc`, `rows ×
    /// cols` of it real) as `init` says.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments, reason = "the tile's operands and shape")]
    unsafe fn kernel(
        kc: usize,
        pa: *const f32,
        pb: *const f32,
        c: *mut f32,
        rsc: isize,
        rows: usize,
        cols: usize,
        init: super::Init,
    ) {
        // SAFETY: `pa` holds kc × MR, `pb` kc × NR values; the tile's real part is the
        // caller's C, a bias holds its cols values.
        unsafe {
            // Twenty-four named accumulators (of the 32 zmm registers; an array of them was kept
            // in memory by the compiler).
            let z = _mm512_setzero_ps();
            let (mut c00, mut c01, mut c10, mut c11, mut c20, mut c21, mut c30, mut c31) = (z, z, z, z, z, z, z, z);
            let (mut c40, mut c41, mut c50, mut c51, mut c60, mut c61, mut c70, mut c71) = (z, z, z, z, z, z, z, z);
            let (mut c80, mut c81, mut c90, mut c91, mut ca0, mut ca1, mut cb0, mut cb1) = (z, z, z, z, z, z, z, z);
            let (mut a, mut b) = (pa, pb);
            for _ in 0..kc {
                let b0 = _mm512_loadu_ps(b);
                let b1 = _mm512_loadu_ps(b.add(16));
                macro_rules! row {
                    ($r:expr, $x:ident, $y:ident) => {
                        let av = _mm512_set1_ps(*a.add($r));
                        $x = _mm512_fmadd_ps(av, b0, $x);
                        $y = _mm512_fmadd_ps(av, b1, $y);
                    };
                }
                row!(0, c00, c01);
                row!(1, c10, c11);
                row!(2, c20, c21);
                row!(3, c30, c31);
                row!(4, c40, c41);
                row!(5, c50, c51);
                row!(6, c60, c61);
                row!(7, c70, c71);
                row!(8, c80, c81);
                row!(9, c90, c91);
                row!(10, ca0, ca1);
                row!(11, cb0, cb1);
                a = a.add(MR);
                b = b.add(NR);
            }
            let acc = [
                [c00, c01],
                [c10, c11],
                [c20, c21],
                [c30, c31],
                [c40, c41],
                [c50, c51],
                [c60, c61],
                [c70, c71],
                [c80, c81],
                [c90, c91],
                [ca0, ca1],
                [cb0, cb1],
            ];
            super::driver::store_tile!(acc, c, rsc, rows, cols, init, _mm512_loadu_ps, _mm512_add_ps, _mm512_storeu_ps);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// The register tile: 6 rows of two ymm registers.
    const MR: usize = super::AVX2_TILE.0;
    const NR: usize = super::AVX2_TILE.1;

    super::driver::entry!("avx2,fma");

    /// The packed panels' product met with the `MR × NR` tile at `c` (row stride `rsc`, `rows ×
    /// cols` of it real) as `init` says.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments, reason = "the tile's operands and shape")]
    unsafe fn kernel(
        kc: usize,
        pa: *const f32,
        pb: *const f32,
        c: *mut f32,
        rsc: isize,
        rows: usize,
        cols: usize,
        init: super::Init,
    ) {
        // SAFETY: `pa` holds kc × MR, `pb` kc × NR values; the tile's real part is the
        // caller's C, a bias holds its cols values.
        unsafe {
            // Twelve named accumulators, two B registers and a broadcast: 15 of the 16 ymm.
            let z = _mm256_setzero_ps();
            let (mut c00, mut c01, mut c10, mut c11, mut c20, mut c21) = (z, z, z, z, z, z);
            let (mut c30, mut c31, mut c40, mut c41, mut c50, mut c51) = (z, z, z, z, z, z);
            let (mut a, mut b) = (pa, pb);
            for _ in 0..kc {
                let b0 = _mm256_loadu_ps(b);
                let b1 = _mm256_loadu_ps(b.add(8));
                macro_rules! row {
                    ($r:expr, $x:ident, $y:ident) => {
                        let av = _mm256_broadcast_ss(&*a.add($r));
                        $x = _mm256_fmadd_ps(av, b0, $x);
                        $y = _mm256_fmadd_ps(av, b1, $y);
                    };
                }
                row!(0, c00, c01);
                row!(1, c10, c11);
                row!(2, c20, c21);
                row!(3, c30, c31);
                row!(4, c40, c41);
                row!(5, c50, c51);
                a = a.add(MR);
                b = b.add(NR);
            }
            let acc = [[c00, c01], [c10, c11], [c20, c21], [c30, c31], [c40, c41], [c50, c51]];
            super::driver::store_tile!(acc, c, rsc, rows, cols, init, _mm256_loadu_ps, _mm256_add_ps, _mm256_storeu_ps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Out;

    /// An empty sum: a product writes zeros, a Linear its bias.
    #[test]
    fn an_empty_product_writes_the_bias_or_zeros() {
        let bias = [0.5f32, -1.0, 2.0];
        for kernel in [super::detected(), None] {
            let packed = super::PackedWeight::new_for(&[], 3, 0, kernel);
            let mut c = [f32::NAN; 6];
            super::matmul(&[], 0, 2, &packed, &mut c, 3, Out::Set);
            assert_eq!(c, [0.0; 6]);
            super::matmul(&[], 0, 2, &packed, &mut c, 3, Out::Bias(&bias));
            assert_eq!(c, [bias, bias].concat()[..], "{kernel:?}");
        }
    }

    /// The kernel against a plain triple loop at edge sizes (tiles and blocks cut short),
    /// packed weights and strided, scaled operands.
    #[test]
    fn equals_the_plain_product() {
        let mut s = 1u32;
        let mut r = || {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (s >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        // Tiles cut short in rows (of 12 and of 6) and columns (in either half of a panel).
        for &(m, k, n) in
            &[(1, 1, 1), (7, 3, 5), (8, 256, 32), (9, 257, 33), (13, 40, 50), (70, 300, 1100), (3, 600, 2)]
        {
            let a: Vec<f32> = (0..m * k).map(|_| r()).collect();
            // B stored transposed (n × k), as a Linear weight.
            let bt: Vec<f32> = (0..n * k).map(|_| r()).collect();
            // Every kernel this CPU runs, and matrixmultiply's dense copy.
            let kernels =
                [super::avx512().then_some(super::Kernel::Avx512), super::avx2().then_some(super::Kernel::Avx2)];
            for kernel in kernels.into_iter().flatten().map(Some).chain([None]) {
                let packed = super::PackedWeight::new_for(&bt, n, k, kernel);
                // Written, not added to: old values (NaN here) never read.
                let mut set = vec![f32::NAN; m * n];
                super::matmul(&a, k, m, &packed, &mut set, n, Out::Set);
                for i in 0..m {
                    for j in 0..n {
                        let want: f32 = (0..k).map(|p| a[i * k + p] * bt[j * k + p]).sum::<f32>();
                        let got = set[i * n + j];
                        assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "set, {kernel:?} {m}×{k}×{n}: {got}");
                    }
                }
                // A Linear: the bias plus the product (old values never read).
                let bias: Vec<f32> = (0..n).map(|_| r()).collect();
                let mut linear = vec![f32::NAN; m * n];
                super::matmul(&a, k, m, &packed, &mut linear, n, Out::Bias(&bias));
                for i in 0..m {
                    for j in 0..n {
                        let want: f32 = (0..k).map(|p| a[i * k + p] * bt[j * k + p]).sum::<f32>() + bias[j];
                        let got = linear[i * n + j];
                        assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "bias, {kernel:?} {m}×{k}×{n}");
                    }
                }
            }
            // The same operand from a strided source (every other element of a wider buffer).
            let wide: Vec<f32> = bt.iter().flat_map(|&v| [v, 9.0]).collect();
            let strided = super::PackedWeight::from_strided(&wide, k, n, 2, 2 * k, 2.0);
            let mut c2 = vec![0f32; m * (n + 3)];
            let a2: Vec<f32> = a.chunks(k.max(1)).flat_map(|r| r.iter().copied().chain([7.0, 7.0])).collect();
            super::matmul(&a2, k + 2, m, &strided, &mut c2, n + 3, Out::Set);
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = 2.0 * (0..k).map(|p| a[i * k + p] * bt[j * k + p]).sum::<f32>();
                    let got = c2[i * (n + 3) + j];
                    assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "strided {m}×{k}×{n} [{i},{j}]");
                }
                assert!(c2[i * (n + 3) + n..][..3].iter().all(|&v| v == 0.0), "beyond the row's n columns");
            }
        }
    }
}

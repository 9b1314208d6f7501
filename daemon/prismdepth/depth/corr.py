"""The matcher's correlation kernels: SIMD correlation blocks, integral images, window norms, peak fitting.

The row search (:mod:`prismdepth.depth.match`) correlates a source patch with
every candidate patch of one rectified row. These are its pieces, each small
and typed, each with a numpy twin in ``tests/reference.py``:

* :func:`integrals` -- integral images of a half (pixel, square, product with
  the right neighbour), so any window's sum, sum of squares and the sums a
  fractional column blends come in four reads;
* :func:`inv_norms` -- 1 / ||patch - mean|| of every window of a half;
* the correlation block (:func:`_make_corr_block`), an LLVM intrinsic that
  keeps eight candidates per vector in registers across all the taps, with a
  plain loop where there is no JIT (``NUMBA_DISABLE_JIT=1``). It is written in
  LLVM's target-independent vector IR (``<8 x float>``, ``llvm.fma.v8f32``), not
  in x86 intrinsics: LLVM gives it one AVX2 register per vector on x86-64 and
  two NEON registers on aarch64 (a Pi 4 or 5), with the same fused multiply-adds
  in the same order, so the points are the same bit for bit on both
  (``scripts/check-arm64`` compares them);
* ZNCC at a fractional column (:func:`_frac_zncc`), the parabola vertex
  (:func:`_vertex`) and the uniqueness test's competitor (:func:`_second_peak`).
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np
from numba import types as _nt
from numba.extending import intrinsic as _intrinsic
from numpy.typing import NDArray

__all__ = ["FLAT_REL_STD", "FLAT_ABS_STD", "MAX_CANDIDATES", "integrals", "inv_norms"]

#: A patch counts as flat when its standard deviation is at most
#: ``FLAT_REL_STD * |mean| + FLAT_ABS_STD`` (intensity units). Relative, so the
#: test does not depend on exposure; one 8-bit quantum in an 81-pixel patch of
#: mean 255 is still 4x above it. The absolute term only guards black patches.
FLAT_REL_STD = 1e-4


FLAT_ABS_STD = 1e-12



_VW = 8  #: float32 lanes of one vector (an AVX2 register on x86-64, two NEON registers on aarch64)


def _make_corr_block(n_vec: int, tap_row_sets: int = 2):
    """An intrinsic computing ``8 n_vec`` correlations of one row of candidates with a patch read in place.

    ``corr(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld)`` does, readably
    (``out_ld`` is unused: one row)::

        for x in range(8 * n_vec):
            out[out_off + x] = a_scale * sum((a[a_off + dy * a_ld + dx] - a_mean) * dl[dl_off + dy * ldw + dx + x]
                                             for dy in range(size) for dx in range(size))

    (float32, FMA): the correlations with the zero-mean, unit-norm patch of
    an image (``a_ld`` its row length) without first copying it out
    normalised (numba's copy loop, with its negative-index checks, cost more
    than the correlations of a 25 x 25 patch). Why an intrinsic: that loop
    nest is what numba generates well only with the ``n_vec`` sums held in
    vector registers across all the taps, and numba's loop vectoriser cannot
    keep them there (its inner loop of ~20 columns reloads and stores them
    per tap: 4x slower in a micro-benchmark) and its SLP vectoriser is off.
    ``tap_row_sets`` accumulator sets take the patch's rows in turn and are
    added at the end, so that the FMA latency (4 cycles) is hidden: with one
    set each FMA waited for the one before on the same sum (13 x 13 taps:
    ~850 cycles a point where the loads allow ~350); 4 sets for a single
    vector of candidates with a large patch (the refinement's 25 x 25 taps:
    its added time for 4,160 points went from 2.9 to 2.4 ms against two
    sets). Callers must keep every read inside ``dl`` and ``a`` and every
    write inside ``out``: nothing is bounds-checked.
    """
    if tap_row_sets not in (1, 2, 4):
        raise ValueError(f"tap_row_sets must be 1, 2 or 4, got {tap_row_sets}")

    @_intrinsic
    def corr(typingctx, dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld):
        sig = _nt.void(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld)
        return sig, _codegen

    def _codegen(context, builder, signature, args):
        from llvmlite import ir
        from numba.core import cgutils

        st = signature.args
        i64 = ir.IntType(64)
        vec = ir.VectorType(ir.FloatType(), _VW)

        def as_i64(k):
            return context.cast(builder, args[k], st[k], _nt.int64)

        dl_off, ldw, a_off, a_ld, size, out_off = as_i64(1), as_i64(2), as_i64(4), as_i64(5), as_i64(8), as_i64(10)
        a_mean = context.cast(builder, args[6], st[6], _nt.float32)
        a_scale = context.cast(builder, args[7], st[7], _nt.float32)
        dl_data = context.make_array(st[0])(context, builder, args[0]).data
        a_data = context.make_array(st[3])(context, builder, args[3]).data
        out_data = context.make_array(st[9])(context, builder, args[9]).data
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]),
                                             "llvm.fma.v8f32")
        undef = ir.Constant(vec, ir.Undefined)
        lane0 = ir.Constant(ir.IntType(32), 0)
        zeros = ir.Constant(ir.VectorType(ir.IntType(32), _VW), [0] * _VW)

        def broadcast(x):  # a float32 in every lane
            return builder.shuffle_vector(builder.insert_element(undef, x, lane0), undef, zeros)

        scale = broadcast(a_scale)
        acc = [[cgutils.alloca_once_value(builder, ir.Constant(vec, [0.0] * _VW)) for _ in range(n_vec)]
               for _ in range(tap_row_sets)]

        def taps(dy, which):
            row = builder.add(dl_off, builder.mul(dy, ldw))
            a_row = builder.add(a_off, builder.mul(dy, a_ld))
            with cgutils.for_range(builder, size) as loop_dx:
                dx = loop_dx.index
                w = builder.fsub(builder.load(builder.gep(a_data, [builder.add(a_row, dx)])), a_mean)
                wv = broadcast(w)
                base = builder.add(row, dx)
                for v in range(n_vec):
                    p = builder.gep(dl_data, [builder.add(base, ir.Constant(i64, _VW * v))])
                    x = builder.load(builder.bitcast(p, vec.as_pointer()), align=4, typ=vec)
                    slot = acc[which][v]
                    builder.store(builder.call(fma, [wv, x, builder.load(slot, typ=vec)]), slot)

        # The patch's rows in groups of tap_row_sets, one accumulator set each, then the rows left over.
        n_sets = ir.Constant(i64, tap_row_sets)
        n_groups = builder.sdiv(size, n_sets)
        with cgutils.for_range(builder, n_groups) as loop_g:
            dy0 = builder.mul(loop_g.index, n_sets)
            for j in range(tap_row_sets):
                taps(builder.add(dy0, ir.Constant(i64, j)), j)
        done = builder.mul(n_groups, n_sets)
        with cgutils.for_range(builder, builder.sub(size, done)) as loop_rest:
            taps(builder.add(done, loop_rest.index), 0)
        for v in range(n_vec):
            p = builder.gep(out_data, [builder.add(out_off, ir.Constant(i64, _VW * v))])
            total = builder.load(acc[0][v], typ=vec)
            for extra in acc[1:]:
                total = builder.fadd(total, builder.load(extra[v], typ=vec))
            builder.store(builder.fmul(total, scale), builder.bitcast(p, vec.as_pointer()), align=4)
        return context.get_dummy_value()

    return corr


#: With NUMBA_DISABLE_JIT=1 (coverage runs) there is no LLVM to emit the intrinsic: plain loops instead.
_PLAIN_CORR = bool(_nb.config.DISABLE_JIT)


@_nb.njit(cache=True, nogil=True, inline="always")
def _second_peak(prof, valid, n_cand, j_best):  # pragma: no cover - compiled
    """The uniqueness test's competitor: the best local maximum of the valid profile other than ``j_best``.

    A sample counts when it is not below its valid neighbours and strictly above the one before it
    (see DepthParams.uniqueness); -inf when there is none.
    """
    second = -np.inf
    for j in range(n_cand):
        if j == j_best or not valid[j]:
            continue
        z = prof[j]
        if j > 0 and valid[j - 1] and not z > prof[j - 1]:
            continue
        if j < n_cand - 1 and valid[j + 1] and not z >= prof[j + 1]:
            continue
        if z > second:
            second = z
    return second


@_nb.njit(cache=True, nogil=True, inline="always")
def _vertex(f_m, f_0, f_p, limit):  # pragma: no cover - compiled
    """Offset of the parabola through three equally spaced samples' vertex, in steps, within +-limit (0 if flat)."""
    curv = f_m - 2.0 * f_0 + f_p
    delta = 0.5 * (f_m - f_p) / curv if curv < 0.0 else 0.0
    return min(max(delta, -limit), limit)



#: Largest number of candidates per point: blocks of up to four vectors (32 candidates) each.
#: The benchmark rigs need ~22 (a 9-10 px span and a 6 px margin either side); a rig with curves
#: longer than this, less the margins, is refused by build_rectification.
MAX_CANDIDATES = 16 * _VW


@_nb.njit(_nt.void(_nt.Array(_nt.float32, 2, "C", readonly=True), _nt.float64[:, :, ::1]), cache=True, nogil=True)
def _integrals_kernel(img, out):  # pragma: no cover - compiled
    height, width = img.shape
    for q in range(3):
        for x in range(width + 1):
            out[q, 0, x] = 0.0
    for y in range(height):
        s = 0.0
        sq = 0.0
        sp = 0.0
        out[0, y + 1, 0] = 0.0
        out[1, y + 1, 0] = 0.0
        out[2, y + 1, 0] = 0.0
        for x in range(width):
            a = np.float64(img[y, x])
            if x + 1 < width:
                p = a * np.float64(img[y, x + 1])
            elif x > 0:
                p = np.float64(img[y, x - 1]) * a  # the last column repeats the one before
            else:
                p = 0.0
            s += a
            sq += a * a
            sp += p
            out[0, y + 1, x + 1] = out[0, y, x + 1] + s
            out[1, y + 1, x + 1] = out[1, y, x + 1] + sq
            out[2, y + 1, x + 1] = out[2, y, x + 1] + sp


def integrals(img: NDArray[np.float32], out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(3, H+1, W+1) integral images of ``img``, ``img**2`` and ``img[:, x] * img[:, x+1]`` (float64).

    ``out[q, y, x]`` sums rows < y and columns < x. The product's last column
    (no right neighbour) repeats the one before. The numpy twin is
    :func:`integrals_numpy`. ``out``: a buffer to fill (e.g. :func:`scratch`).
    """
    img = np.ascontiguousarray(img, dtype=np.float32)
    if img.flags.writeable:
        img = img.view()
        img.flags.writeable = False
    want = (3, img.shape[0] + 1, img.shape[1] + 1)
    if out is None:
        out = np.empty(want)
    elif out.shape != want:  # the kernel writes unchecked
        raise ValueError(f"integrals of a {img.shape} image need out of shape {want}, got {out.shape}; "
                         f"ask scratch() for this shape")
    _integrals_kernel(img, out)
    return out


@_nb.njit(cache=True, nogil=True, inline="always")
def _is_flat(v, s, n_pix):  # pragma: no cover - compiled
    """Whether a patch of ``n_pix`` pixels, sum ``s`` and ``v`` = sum of squared deviations, is flat.

    The source patch's test of _row_search_kernel (std <= FLAT_REL_STD |mean| + FLAT_ABS_STD), and at
    least the absolute floor 1e-12 per pixel. Relative, because ``v`` comes from float64 integral
    images, whose box differences lose ~eps times the integral's value to cancellation: a flat patch
    near the far corner of a bright 1100 x 1200 window has ``v`` ~ 1e-10, not 0, and with an absolute
    floor alone its 1 / norm was ~6e4 and its ZNCCs anything (7.6 was accepted as a match).
    """
    lim = FLAT_REL_STD * abs(s) / n_pix + FLAT_ABS_STD
    return v <= max(1e-12 * n_pix, n_pix * lim * lim)


@_nb.njit(_nt.void(_nt.Array(_nt.float64, 3, "C", readonly=True), _nt.int64, _nt.float32[:, ::1]),
          cache=True, nogil=True, error_model="numpy")
def _inv_norm_kernel(integ, r, out):  # pragma: no cover - compiled
    """``out[y, x]`` = 1 / ||patch - mean|| of the (2r+1)^2 window centred on (x, y); 0 where flat (_is_flat) or
    cut off."""
    height, width = out.shape
    n_pix = (2 * r + 1) * (2 * r + 1)
    inv_n = 1.0 / n_pix
    tiny = 1e-12 * n_pix
    out[:, :] = 0.0
    for y in range(r, height - r):
        # Branch-free over the row so that LLVM vectorises it: four shifted row reads per quantity.
        s_hi = integ[0, y + r + 1]
        s_lo = integ[0, y - r]
        q_hi = integ[1, y + r + 1]
        q_lo = integ[1, y - r]
        for x in range(r, width - r):
            s = s_hi[x + r + 1] - s_lo[x + r + 1] - s_hi[x - r] + s_lo[x - r]
            q = q_hi[x + r + 1] - q_lo[x + r + 1] - q_hi[x - r] + q_lo[x - r]
            v = q - s * s * inv_n
            flat = _is_flat(v, s, n_pix)
            out[y, x] = np.float32(0.0 if flat else 1.0) / np.float32(math.sqrt(max(v, tiny)))


def inv_norms(integ: NDArray[np.float64], radius_px: int, out: NDArray[np.float32] | None = None
              ) -> NDArray[np.float32]:
    """(H, W) per window centre, 1 / ||patch - mean|| from :func:`integrals` (0: not inside, or flat: std at most
    ``FLAT_REL_STD`` times the mean, as the source patches' test)."""
    integ = np.ascontiguousarray(integ, dtype=np.float64)
    if integ.flags.writeable:
        integ = integ.view()
        integ.flags.writeable = False
    # The kernel indexes unchecked: the integrals must have their three planes, and out the image's shape.
    if integ.ndim != 3 or integ.shape[0] != 3:
        raise ValueError(f"inv_norms needs integrals() of an (H, W) image, shape (3, H + 1, W + 1), got {integ.shape}")
    want = (integ.shape[1] - 1, integ.shape[2] - 1)
    if out is None:
        out = np.empty(want, dtype=np.float32)
    elif out.shape != want:
        raise ValueError(f"inv_norms of integrals {integ.shape} need out of shape {want}, got {out.shape}; "
                         f"ask scratch() for this shape")
    _inv_norm_kernel(integ, int(radius_px), out)
    return out


# One row of candidates: two accumulator sets for the search's patches, four for the refinement's single
# vector of candidates (see _make_corr_block's tap_row_sets).
_row_corr_1, _row_corr_2, _row_corr_3, _row_corr_4 = (_make_corr_block(n, tap_row_sets=2) for n in (1, 2, 3, 4))
_row_corr_1_sets4 = _make_corr_block(1, tap_row_sets=4)


@_nb.njit(_nt.void(_nt.float32[::1], _nt.int64, _nt.int64, _nt.Array(_nt.float32, 1, "C", readonly=True), _nt.int64,
                   _nt.int64, _nt.float32, _nt.float32, _nt.int64, _nt.float32[::1], _nt.int64),
          cache=True, nogil=True)
def _row_corr(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, n_vec):  # pragma: no cover - compiled
    """``8 n_vec`` (n_vec 1..4) correlations of one row with the unit patch of ``a`` at ``a_off`` (rows ``a_ld``
    apart): ``out[x] = a_scale * sum((a[patch] - a_mean) * dl[patch at column x])``."""
    if _PLAIN_CORR:
        for x in range(_VW * n_vec):
            s = np.float32(0.0)
            for dy in range(size):
                for dx in range(size):
                    s += (a[a_off + dy * a_ld + dx] - a_mean) * dl[dl_off + dy * ldw + dx + x]
            out[x] = s * a_scale
    elif n_vec == 4:
        _row_corr_4(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    elif n_vec == 3:
        _row_corr_3(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    elif n_vec == 2:
        _row_corr_2(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    else:
        _row_corr_1(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)


@_nb.njit(cache=True, nogil=True, inline="always")
def _box(integ, q, x, y, r):  # pragma: no cover - compiled
    """Sum of quantity ``q`` of :func:`integrals` over the (2r+1)^2 window centred on (x, y)."""
    return (integ[q, y + r + 1, x + r + 1] - integ[q, y - r, x + r + 1]
            - integ[q, y + r + 1, x - r] + integ[q, y - r, x - r])


@_nb.njit(cache=True, nogil=True, inline="always")
def _frac_zncc(cw, j0, integ, xf, y, r, n_pix):  # pragma: no cover - compiled
    """ZNCC at the fractional column ``xf``: the patch blended linearly from columns x0 and x0 + 1.

    Linear in the patch, so the numerator blends the two integer
    correlations ``cw`` (column ``j0 + j`` at ``cw[j]``) and the variance the
    box sums of the two columns and of their product.
    """
    x0 = int(math.floor(xf))
    w = xf - x0
    # On a column exactly (w == 0) only that column: x0 + 1 may be past the search (an exact tie of
    # the first parabola puts a refinement sample on the last candidate), and its weight is 0 anyway.
    x1 = x0 + 1 if w > 0.0 else x0
    num = (1.0 - w) * cw[x0 - j0] + w * cw[x1 - j0]
    s = (1.0 - w) * _box(integ, 0, x0, y, r) + w * _box(integ, 0, x1, y, r)
    q = ((1.0 - w) * (1.0 - w) * _box(integ, 1, x0, y, r) + 2.0 * w * (1.0 - w) * _box(integ, 2, x0, y, r)
         + w * w * _box(integ, 1, x1, y, r))
    var = q - s * s / n_pix
    return 0.0 if _is_flat(var, s, n_pix) else num / math.sqrt(var)


@_nb.njit(cache=True, nogil=True, inline="always")
def _refine_step(cw, j0, integ, x, y, r, n_pix, fine):  # pragma: no cover - compiled
    """One parabola through the ZNCCs at ``x`` and ``fine`` px either side (see _frac_zncc's ``cw``, ``j0``).

    Returns the move to its vertex, px (within +-fine), and the best of the three samples.
    """
    g_m = _frac_zncc(cw, j0, integ, x - fine, y, r, n_pix)
    g_0 = _frac_zncc(cw, j0, integ, x, y, r, n_pix)
    g_p = _frac_zncc(cw, j0, integ, x + fine, y, r, n_pix)
    return _vertex(g_m, g_0, g_p, 1.0) * fine, max(g_m, g_0, g_p)


@_nb.njit(cache=True, nogil=True, inline="always")
def _patch_norm(src_integ, x, y, r):  # pragma: no cover - compiled
    """``(mean, 1 / norm)`` of the (2r+1)^2 patch of the source at (x, y), float32, from its integrals;
    ``(mean, 0)`` if it is flat. With them _row_corr correlates the zero-mean, unit-norm patch in place."""
    size = 2 * r + 1
    n_pix = size * size
    mean = _box(src_integ, 0, x, y, r) / n_pix
    var = max(_box(src_integ, 1, x, y, r) / n_pix - mean * mean, 0.0)
    if math.sqrt(var) <= FLAT_REL_STD * abs(mean) + FLAT_ABS_STD:
        return np.float32(mean), np.float32(0.0)
    return np.float32(mean), np.float32(1.0 / math.sqrt(var * n_pix))


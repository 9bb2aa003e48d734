"""Warp kernels of the motion stage: OpenCV's MOG2 per-pixel update, one thread per pixel.

``mog2_update`` is OpenCV's ``MOG2Invoker`` loop (``bgfg_gaussmix2.cpp``) for one pixel, the same
statements in the same order (mode walk with early fit, in-loop pruning that shortens the walk,
bubble-up of the absorbing or new mode, renormalisation, shadow test), so its state and masks
follow OpenCV's bit for bit up to float contraction. The torch transcription in
``stickwarp.motion.background`` computes the same thing with per-mode masks.

Layouts (flat float32 arrays, ``HW = height * width``, ``p = b * HW + q``):
frame ``[(b * C + c) * HW + q]``; weight, variance ``[(b * M + m) * HW + q]``;
mean ``[((b * M + m) * C + c) * HW + q]``; nmodes and mask ``[p]``.
"""

from __future__ import annotations

import warp as wp

# No fused multiply-adds on CUDA: MOG2's branch tests (match, shadow) then round as in OpenCV's CPU
# loop and as on Warp's CPU back end; on an H100 the fused build disagreed with OpenCV on 3% of
# one frame's pixels (colour, shadows on).
wp.set_module_options({"fuse_fp": False})


@wp.func
def _swap(a: wp.array(dtype=float), i: int, j: int):
    t = a[i]
    a[i] = a[j]
    a[j] = t


@wp.func
def _swap_modes(weight: wp.array(dtype=float), variance: wp.array(dtype=float), mean: wp.array(dtype=float),
                wbase: int, mbase: int, hw: int, channels: int, i: int, j: int):
    _swap(weight, wbase + i * hw, wbase + j * hw)
    _swap(variance, wbase + i * hw, wbase + j * hw)
    for c in range(channels):
        _swap(mean, mbase + (i * channels + c) * hw, mbase + (j * channels + c) * hw)


@wp.func
def _mog2_pixel(
    frame: wp.array(dtype=float),
    weight: wp.array(dtype=float),
    variance: wp.array(dtype=float),
    mean: wp.array(dtype=float),
    nmodes_used: wp.array(dtype=float),
    mask: wp.array(dtype=wp.uint8),
    learning_rate: wp.array(dtype=float),
    hw: int,
    channels: int,
    nmixtures: int,
    Tb: float,
    Tg: float,
    TB: float,
    var_init: float,
    var_min: float,
    var_max: float,
    ct: float,
    detect_shadows: int,
    tau: float,
    shadow_value: int,
    p: int,
):
    """OpenCV's MOG2Invoker body for pixel ``p`` of the batch (``p = b * hw + q``)."""
    b = p // hw
    q = p - b * hw
    alphaT = learning_rate[0]
    alpha1 = 1.0 - alphaT
    prune = -alphaT * ct
    wbase = b * nmixtures * hw + q
    mbase = b * nmixtures * channels * hw + q
    fbase = b * channels * hw + q

    background = int(0)
    fits = int(0)
    nmodes = int(nmodes_used[p])
    n_new_modes = nmodes
    total = float(0.0)
    mode = int(0)
    while mode < nmodes:
        w = alpha1 * weight[wbase + mode * hw] + prune
        swap_count = int(0)
        if fits == 0:
            var = variance[wbase + mode * hw]
            dist2 = float(0.0)
            for c in range(channels):
                d = mean[mbase + (mode * channels + c) * hw] - frame[fbase + c * hw]
                dist2 += d * d
            if total < TB:
                if dist2 < Tb * var:
                    background = 1
            if dist2 < Tg * var:
                fits = 1
                w += alphaT
                k = alphaT / w
                for c in range(channels):
                    i = mbase + (mode * channels + c) * hw
                    mean[i] = mean[i] - k * (mean[i] - frame[fbase + c * hw])
                varnew = var + k * (dist2 - var)
                varnew = wp.max(varnew, var_min)
                varnew = wp.min(varnew, var_max)
                variance[wbase + mode * hw] = varnew
                i = mode
                while i > 0:
                    if w < weight[wbase + (i - 1) * hw]:
                        break
                    swap_count += 1
                    _swap_modes(weight, variance, mean, wbase, mbase, hw, channels, i, i - 1)
                    i -= 1
        if w < -prune:
            w = 0.0
            nmodes -= 1
        weight[wbase + (mode - swap_count) * hw] = w
        total += w
        mode += 1

    inv = 1.0 / total
    for m in range(nmodes):
        weight[wbase + m * hw] = weight[wbase + m * hw] * inv

    nmodes = n_new_modes
    if fits == 0 and alphaT > 0.0:
        slot = nmixtures - 1
        if nmodes == nmixtures:
            slot = nmixtures - 1
        else:
            slot = nmodes
            nmodes += 1
        if nmodes == 1:
            weight[wbase + slot * hw] = 1.0
        else:
            weight[wbase + slot * hw] = alphaT
            for i in range(nmodes - 1):
                weight[wbase + i * hw] = weight[wbase + i * hw] * alpha1
        for c in range(channels):
            mean[mbase + (slot * channels + c) * hw] = frame[fbase + c * hw]
        variance[wbase + slot * hw] = var_init
        i = nmodes - 1
        while i > 0:
            if alphaT < weight[wbase + (i - 1) * hw]:
                break
            _swap_modes(weight, variance, mean, wbase, mbase, hw, channels, i, i - 1)
            i -= 1

    nmodes_used[p] = float(nmodes)
    out = int(255)
    if background == 1:
        out = 0
    elif detect_shadows != 0:
        # detectShadowGMM
        t_weight = float(0.0)
        m = int(0)
        while m < nmodes:
            num = float(0.0)
            den = float(0.0)
            for c in range(channels):
                mu = mean[mbase + (m * channels + c) * hw]
                x = frame[fbase + c * hw]
                num += x * mu
                den += mu * mu
            if den == 0.0:
                break
            if num <= den and num >= tau * den:
                a = num / den
                dist2a = float(0.0)
                for c in range(channels):
                    dd = a * mean[mbase + (m * channels + c) * hw] - frame[fbase + c * hw]
                    dist2a += dd * dd
                if dist2a < Tb * variance[wbase + m * hw] * a * a:
                    out = shadow_value
                    break
            t_weight += weight[wbase + m * hw]
            if t_weight > TB:
                break
            m += 1
    mask[p] = wp.uint8(out)


@wp.kernel
def mog2_update(
    frame: wp.array(dtype=float),
    weight: wp.array(dtype=float),
    variance: wp.array(dtype=float),
    mean: wp.array(dtype=float),
    nmodes_used: wp.array(dtype=float),
    mask: wp.array(dtype=wp.uint8),
    learning_rate: wp.array(dtype=float),
    hw: int,
    channels: int,
    nmixtures: int,
    Tb: float,
    Tg: float,
    TB: float,
    var_init: float,
    var_min: float,
    var_max: float,
    ct: float,
    detect_shadows: int,
    tau: float,
    shadow_value: int,
    first_pixel: int,
):
    """One thread per pixel (CUDA); a launch may cover some streams only (first_pixel = b0 * hw)."""
    _mog2_pixel(frame, weight, variance, mean, nmodes_used, mask, learning_rate, hw, channels, nmixtures, Tb, Tg, TB,
                var_init, var_min, var_max, ct, detect_shadows, tau, shadow_value, wp.tid() + first_pixel)


@wp.kernel
def mog2_update_rows(
    frame: wp.array(dtype=float),
    weight: wp.array(dtype=float),
    variance: wp.array(dtype=float),
    mean: wp.array(dtype=float),
    nmodes_used: wp.array(dtype=float),
    mask: wp.array(dtype=wp.uint8),
    learning_rate: wp.array(dtype=float),
    hw: int,
    channels: int,
    nmixtures: int,
    Tb: float,
    Tg: float,
    TB: float,
    var_init: float,
    var_min: float,
    var_max: float,
    ct: float,
    detect_shadows: int,
    tau: float,
    shadow_value: int,
    first_pixel: int,
    row_length: int,
):
    """CPU: one thread per image row of ``row_length`` pixels, the same per-pixel function in order
    (no per-pixel launch overhead, sequential memory access); row ``r`` starts at first_pixel + r * row_length."""
    start = first_pixel + wp.tid() * row_length
    for x in range(row_length):
        _mog2_pixel(frame, weight, variance, mean, nmodes_used, mask, learning_rate, hw, channels, nmixtures, Tb, Tg, TB,
                var_init, var_min, var_max, ct, detect_shadows, tau, shadow_value, start + x)


# --- Farnebäck flow: the per-pixel steps of OpenCV's optflowgf.cpp --------------------------------
# Arrays are (B, C, H, W) float32 (torch's layout, shared through wp.from_torch); one thread per
# output element. The polynomial expansion and the pyramid stay torch convolutions.


vec5 = wp.types.vector(length=5, dtype=float)


@wp.func
def farneback_matrices(
    R0: wp.array4d(dtype=float),
    R1: wp.array4d(dtype=float),
    flow: wp.array4d(dtype=float),
    border_x: wp.array(dtype=float),
    border_y: wp.array(dtype=float),
    b: int,
    y: int,
    x: int,
):
    """FarnebackUpdateMatrices at one pixel: (G11, G12, G22, h1, h2) for the current flow there."""
    width = R0.shape[3]
    height = R0.shape[2]
    dx = flow[b, 0, y, x]
    dy = flow[b, 1, y, x]
    fx = float(x) + dx
    fy = float(y) + dy
    x1 = int(wp.floor(fx))
    y1 = int(wp.floor(fy))
    r2 = float(0.0)
    r3 = float(0.0)
    r4 = R0[b, 2, y, x]
    r5 = R0[b, 3, y, x]
    r6 = R0[b, 4, y, x] * 0.5
    if x1 >= 0 and x1 < width - 1 and y1 >= 0 and y1 < height - 1:
        fx -= float(x1)
        fy -= float(y1)
        a00 = (1.0 - fx) * (1.0 - fy)
        a01 = fx * (1.0 - fy)
        a10 = (1.0 - fx) * fy
        a11 = fx * fy
        r2 = a00 * R1[b, 0, y1, x1] + a01 * R1[b, 0, y1, x1 + 1] + a10 * R1[b, 0, y1 + 1, x1] + a11 * R1[b, 0, y1 + 1, x1 + 1]
        r3 = a00 * R1[b, 1, y1, x1] + a01 * R1[b, 1, y1, x1 + 1] + a10 * R1[b, 1, y1 + 1, x1] + a11 * R1[b, 1, y1 + 1, x1 + 1]
        s4 = a00 * R1[b, 2, y1, x1] + a01 * R1[b, 2, y1, x1 + 1] + a10 * R1[b, 2, y1 + 1, x1] + a11 * R1[b, 2, y1 + 1, x1 + 1]
        s5 = a00 * R1[b, 3, y1, x1] + a01 * R1[b, 3, y1, x1 + 1] + a10 * R1[b, 3, y1 + 1, x1] + a11 * R1[b, 3, y1 + 1, x1 + 1]
        s6 = a00 * R1[b, 4, y1, x1] + a01 * R1[b, 4, y1, x1 + 1] + a10 * R1[b, 4, y1 + 1, x1] + a11 * R1[b, 4, y1 + 1, x1 + 1]
        r4 = (R0[b, 2, y, x] + s4) * 0.5
        r5 = (R0[b, 3, y, x] + s5) * 0.5
        r6 = (R0[b, 4, y, x] + s6) * 0.25
    r2 = (R0[b, 0, y, x] - r2) * 0.5
    r3 = (R0[b, 1, y, x] - r3) * 0.5
    r2 += r4 * dy + r6 * dx
    r3 += r6 * dy + r5 * dx
    s = border_x[x] * border_y[y]
    r2 *= s
    r3 *= s
    r4 *= s
    r5 *= s
    r6 *= s
    return vec5(r4 * r4 + r6 * r6, (r4 + r5) * r6, r5 * r5 + r6 * r6, r4 * r2 + r6 * r3, r6 * r2 + r5 * r3)


@wp.func
def farneback_matrices_cl(
    R0: wp.array3d(dtype=vec5),
    R1: wp.array3d(dtype=vec5),
    flow: wp.array4d(dtype=float),
    border_x: wp.array(dtype=float),
    border_y: wp.array(dtype=float),
    b: int,
    y: int,
    x: int,
):
    """farneback_matrices with channels-last coefficients (B, h, w) vec5: the same arithmetic."""
    width = R0.shape[2]
    height = R0.shape[1]
    dx = flow[b, 0, y, x]
    dy = flow[b, 1, y, x]
    fx = float(x) + dx
    fy = float(y) + dy
    x1 = int(wp.floor(fx))
    y1 = int(wp.floor(fy))
    r2 = float(0.0)
    r3 = float(0.0)
    c0 = R0[b, y, x]
    r4 = c0[2]
    r5 = c0[3]
    r6 = c0[4] * 0.5
    if x1 >= 0 and x1 < width - 1 and y1 >= 0 and y1 < height - 1:
        fx -= float(x1)
        fy -= float(y1)
        a00 = (1.0 - fx) * (1.0 - fy)
        a01 = fx * (1.0 - fy)
        a10 = (1.0 - fx) * fy
        a11 = fx * fy
        sv = a00 * R1[b, y1, x1] + a01 * R1[b, y1, x1 + 1] + a10 * R1[b, y1 + 1, x1] + a11 * R1[b, y1 + 1, x1 + 1]
        r2 = sv[0]
        r3 = sv[1]
        s4 = sv[2]
        s5 = sv[3]
        s6 = sv[4]
        r4 = (c0[2] + s4) * 0.5
        r5 = (c0[3] + s5) * 0.5
        r6 = (c0[4] + s6) * 0.25
    r2 = (c0[0] - r2) * 0.5
    r3 = (c0[1] - r3) * 0.5
    r2 += r4 * dy + r6 * dx
    r3 += r6 * dy + r5 * dx
    s = border_x[x] * border_y[y]
    r2 *= s
    r3 *= s
    r4 *= s
    r5 *= s
    r6 *= s
    return vec5(r4 * r4 + r6 * r6, (r4 + r5) * r6, r5 * r5 + r6 * r6, r4 * r2 + r6 * r3, r6 * r2 + r5 * r3)


@wp.kernel
def farneback_update_matrices(
    R0: wp.array4d(dtype=float),
    R1: wp.array4d(dtype=float),
    flow: wp.array4d(dtype=float),
    border_x: wp.array(dtype=float),
    border_y: wp.array(dtype=float),
    M: wp.array4d(dtype=float),
):
    """FarnebackUpdateMatrices: per-pixel normal equations (5 channels) for the current flow."""
    b, y, x = wp.tid()
    v = farneback_matrices(R0, R1, flow, border_x, border_y, b, y, x)
    for c in range(5):
        M[b, c, y, x] = v[c]


@wp.kernel
def farneback_average_rows(M: wp.array4d(dtype=float), weights: wp.array(dtype=float), out: wp.array4d(dtype=float)):
    """Vertical pass of the averaging window (replicated border): out = sum_k w[k] M[y + k - m]."""
    b, c, y, x = wp.tid()
    height = M.shape[2]
    m = (weights.shape[0] - 1) // 2
    acc = float(0.0)
    for k in range(weights.shape[0]):
        yy = wp.clamp(y + k - m, 0, height - 1)
        acc += weights[k] * M[b, c, yy, x]
    out[b, c, y, x] = acc


@wp.kernel
def farneback_average_cols_solve(V: wp.array4d(dtype=float), weights: wp.array(dtype=float), flow: wp.array4d(dtype=float)):
    """Horizontal pass of the averaging window, then the 2x2 solve of FarnebackUpdateFlow."""
    b, y, x = wp.tid()
    width = V.shape[3]
    m = (weights.shape[0] - 1) // 2
    g11 = float(0.0)
    g12 = float(0.0)
    g22 = float(0.0)
    h1 = float(0.0)
    h2 = float(0.0)
    for k in range(weights.shape[0]):
        xx = wp.clamp(x + k - m, 0, width - 1)
        w = weights[k]
        g11 += w * V[b, 0, y, xx]
        g12 += w * V[b, 1, y, xx]
        g22 += w * V[b, 2, y, xx]
        h1 += w * V[b, 3, y, xx]
        h2 += w * V[b, 4, y, xx]
    idet = 1.0 / (g11 * g22 - g12 * g12 + 1.0e-3)
    flow[b, 0, y, x] = (g11 * h2 - g12 * h1) * idet
    flow[b, 1, y, x] = (g22 * h1 - g12 * h2) * idet


# --- Farnebäck flow on CPU: OpenCV's row-streaming loops, one thread per image -----------------
# Warp runs a CPU launch on one core; these kernels walk a whole image in OpenCV's order (a row
# buffer, running sums) so the work per pixel is O(1) in the window size instead of O(window),
# and the arithmetic (float rows, double accumulators) is OpenCV's own. The caller runs one launch
# per camera in its own thread for parallelism. ``scratch`` is the launching thread's buffer.


_POLY_EXP_ROWS: dict[int, object] = {}
POLY_EXP_MAX_N = 15
poly_taps = wp.types.vector(length=POLY_EXP_MAX_N + 1, dtype=float)  # g, xg, xxg for k = 0..n, zero-padded


def farneback_poly_exp_rows(n: int):
    """The FarnebackPolyExp kernel for half-width ``n`` (made once per ``n``): the tap loops have
    constant bounds, so Warp unrolls them (2x faster than a loop over a tap array on CPU).

    Launch with ``dim=B`` and inputs ``src (B, 1, h, w), g, xg, xxg (taps k = 0..n as poly_taps,
    n <= POLY_EXP_MAX_N), ig11, ig03, ig33, ig55 (float64), row (B, w + 2n) vec3 scratch, dst (B, h, w) vec5`` (channels
    last: the five coefficients of a pixel side by side, as OpenCV stores them).
    The vertical sums are float as in OpenCV; the horizontal ones are float too (OpenCV: double),
    which changes the coefficients by ~1e-7 relative; the final scaling by the inverse Gram
    matrix entries is double, as OpenCV's.
    """
    if n in _POLY_EXP_ROWS:
        return _POLY_EXP_ROWS[n]
    if not 1 <= n <= POLY_EXP_MAX_N:
        raise ValueError(f"poly_n: expected 1..{POLY_EXP_MAX_N}, got {n}")
    N = int(n)
    N1 = N + 1  # a plain constant as the loop bound: Warp unrolls range(1, N1), not range(1, N + 1)

    @wp.kernel(module="unique")
    def poly_exp_rows(
        src: wp.array4d(dtype=float),
        g: poly_taps,
        xg: poly_taps,
        xxg: poly_taps,
        ig11: wp.float64,
        ig03: wp.float64,
        ig33: wp.float64,
        ig55: wp.float64,
        row: wp.array2d(dtype=wp.vec3),
        dst: wp.array3d(dtype=vec5),
    ):
        b = wp.tid()
        height = src.shape[2]
        width = src.shape[3]
        for y in range(height):
            # vertical part: [g, xg, xxg] * src along y, replicated border
            for x in range(width):
                v0 = src[b, 0, y, x] * g[0]
                v1 = float(0.0)
                v2 = float(0.0)
                for k in range(1, N1):
                    s0 = src[b, 0, wp.max(y - k, 0), x]
                    s1 = src[b, 0, wp.min(y + k, height - 1), x]
                    p = s0 + s1
                    v0 = v0 + g[k] * p
                    v1 = v1 + xg[k] * (s1 - s0)
                    v2 = v2 + xxg[k] * p
                row[b, x + N] = wp.vec3(v0, v1, v2)
            for x in range(N):
                row[b, N - 1 - x] = row[b, N]
                row[b, width + N + x] = row[b, width + N - 1]
            # horizontal part: r1 ~ 1, r2 ~ x, r3 ~ y, r4 ~ x^2, r5 ~ y^2, r6 ~ xy
            for x in range(width):
                c = row[b, x + N]
                b1 = c[0] * g[0]
                b2 = float(0.0)
                b3 = c[1] * g[0]
                b4 = float(0.0)
                b5 = c[2] * g[0]
                b6 = float(0.0)
                for k in range(1, N1):
                    r = row[b, x + N + k]
                    l = row[b, x + N - k]
                    t = r + l
                    d = r - l
                    b1 = b1 + t[0] * g[k]
                    b4 = b4 + t[0] * xxg[k]
                    b2 = b2 + d[0] * xg[k]
                    b3 = b3 + t[1] * g[k]
                    b6 = b6 + d[1] * xg[k]
                    b5 = b5 + t[2] * g[k]
                dst[b, y, x] = vec5(float(wp.float64(b3) * ig11), float(wp.float64(b2) * ig11),
                                    float(wp.float64(b1) * ig03 + wp.float64(b5) * ig33),
                                    float(wp.float64(b1) * ig03 + wp.float64(b4) * ig33), float(wp.float64(b6) * ig55))

    _POLY_EXP_ROWS[n] = poly_exp_rows
    return poly_exp_rows


@wp.func
def _farneback_ring_row(
    R0: wp.array3d(dtype=vec5),
    R1: wp.array3d(dtype=vec5),
    flow: wp.array4d(dtype=float),
    border_x: wp.array(dtype=float),
    border_y: wp.array(dtype=float),
    ring: wp.array2d(dtype=vec5),
    b: int,
    r: int,
    slots: int,
):
    width = R0.shape[2]
    o = (r % slots) * width
    for x in range(width):
        ring[b, o + x] = farneback_matrices_cl(R0, R1, flow, border_x, border_y, b, r, x)


@wp.kernel
def farneback_update_box_solve_rows(
    R0: wp.array3d(dtype=vec5),
    R1: wp.array3d(dtype=vec5),
    flow: wp.array4d(dtype=float),
    border_x: wp.array(dtype=float),
    border_y: wp.array(dtype=float),
    m: int,
    scale: wp.float64,
    ring: wp.array2d(dtype=vec5),
    vsum: wp.array2d(dtype=wp.float64),
):
    """One Farnebäck iteration of an image on CPU, as OpenCV's FarnebackUpdateFlow_Blur with
    FarnebackUpdateMatrices folded in: the normal equations of row ``y + m`` are computed from the
    current flow when the window reaches it (into a ring of ``2m + 2`` rows), summed by running
    double sums over the (2m+1)^2 box (replicated border) and solved into row ``y`` of ``flow``
    in place. Row ``y + m`` of the flow is still the previous iteration's when it is read, so this
    is the same Jacobi update as the matrices-then-average form. R0, R1: (B, h, w) vec5
    coefficients (channels last), flow (B, 2, h, w). ``ring``: (B, (2m+2) w) scratch,
    ``vsum``: (B, 5 (w + 2m + 2)) scratch."""
    b = wp.tid()
    height = R0.shape[1]
    width = R0.shape[2]
    slots = 2 * m + 2
    base = (m + 1) * 5
    mp2 = wp.float64(float(m + 2))
    for r in range(wp.min(m, height)):
        _farneback_ring_row(R0, R1, flow, border_x, border_y, ring, b, r, slots)
    for x in range(width):
        v = ring[b, x]
        for c in range(5):
            vsum[b, base + x * 5 + c] = wp.float64(v[c]) * mp2
    for y in range(1, m):
        o = (wp.min(y, height - 1) % slots) * width
        for x in range(width):
            v = ring[b, o + x]
            for c in range(5):
                vsum[b, base + x * 5 + c] = vsum[b, base + x * 5 + c] + wp.float64(v[c])
    for y in range(height):
        r1 = y + m
        if r1 < height and r1 >= m:
            _farneback_ring_row(R0, R1, flow, border_x, border_y, ring, b, r1, slots)
        o1 = (wp.min(r1, height - 1) % slots) * width
        o0 = (wp.max(y - m - 1, 0) % slots) * width
        for x in range(width):
            d = ring[b, o1 + x] - ring[b, o0 + x]  # float difference, as OpenCV
            for c in range(5):
                vsum[b, base + x * 5 + c] = vsum[b, base + x * 5 + c] + wp.float64(d[c])
        for x in range((m + 1) * 5):
            vsum[b, base - 1 - x] = vsum[b, base + 4 - x]
            vsum[b, base + width * 5 + x] = vsum[b, base + width * 5 + x - 5]
        g11 = vsum[b, base + 0] * mp2
        g12 = vsum[b, base + 1] * mp2
        g22 = vsum[b, base + 2] * mp2
        h1 = vsum[b, base + 3] * mp2
        h2 = vsum[b, base + 4] * mp2
        for x in range(1, m):
            o = base + x * 5
            g11 += vsum[b, o]
            g12 += vsum[b, o + 1]
            g22 += vsum[b, o + 2]
            h1 += vsum[b, o + 3]
            h2 += vsum[b, o + 4]
        for x in range(width):
            op = base + (x + m) * 5
            om = base + (x - m) * 5 - 5
            g11 += vsum[b, op] - vsum[b, om]
            g12 += vsum[b, op + 1] - vsum[b, om + 1]
            g22 += vsum[b, op + 2] - vsum[b, om + 2]
            h1 += vsum[b, op + 3] - vsum[b, om + 3]
            h2 += vsum[b, op + 4] - vsum[b, om + 4]
            g11_ = g11 * scale
            g12_ = g12 * scale
            g22_ = g22 * scale
            h1_ = h1 * scale
            h2_ = h2 * scale
            idet = wp.float64(1.0) / (g11_ * g22_ - g12_ * g12_ + wp.float64(1.0e-3))
            flow[b, 0, y, x] = float((g11_ * h2_ - g12_ * h1_) * idet)
            flow[b, 1, y, x] = float((g22_ * h1_ - g12_ * h2_) * idet)

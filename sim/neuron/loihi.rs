//! Loihi fixed-point arithmetic as Lava 0.10's bit-accurate models compute it
//! (`PyLifModelBitAcc`, `PyDenseModelBitAcc`).

/// u and v are 24-bit signed.
const UV_BITS: u32 = 24;
const MAX_UV: i64 = 1 << (UV_BITS - 1);
/// Decays are 12-bit fractions of 4096.
const DECAY_SHIFT: u32 = 12;
const DECAY_UNITY: i64 = 1 << DECAY_SHIFT;
/// Activations and thresholds are shifted left by 6 bits into the state's scale.
const ACT_SHIFT: u32 = 6;

/// Bit-accurate LIF parameters of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LifParams {
    /// Current decay, 0..=4095 (the effective factor is `4096 - du - 1`).
    pub du: u32,
    /// Voltage decay, 0..=4096.
    pub dv: u32,
    /// Threshold mantissa; a neuron fires when `v > vth << 6`.
    pub vth: i64,
    /// `bias_mant << bias_exp`, added to v every step.
    pub bias: i64,
    /// Weight exponent of the Dense feeding the layer (`a << weight_exp`).
    pub weight_exp: i32,
}

impl LifParams {
    /// Checks the ranges Lava accepts.
    pub fn new(
        du: u32,
        dv: u32,
        vth: i64,
        bias_mant: i64,
        bias_exp: u32,
        weight_exp: i32,
    ) -> Result<Self, String> {
        if du > 4095 || dv > 4096 {
            return Err(format!(
                "du = {du} or dv = {dv} outside 0..=4095 / 0..=4096"
            ));
        }
        if bias_exp > 24 || !(0..MAX_UV).contains(&vth) || !(-24..=24).contains(&weight_exp) {
            return Err(format!(
                "vth = {vth}, bias_exp = {bias_exp} or weight_exp = {weight_exp} out of range"
            ));
        }
        // The effective bias must fit the 24-bit state it is added to.
        let bias = bias_mant
            .checked_mul(1 << bias_exp)
            .filter(|b| b.abs() < MAX_UV)
            .ok_or_else(|| {
                format!("bias_mant {bias_mant} << bias_exp {bias_exp} exceeds the 24-bit state")
            })?;
        Ok(LifParams {
            du,
            dv,
            vth,
            bias,
            weight_exp,
        })
    }
}

/// `sign(p) * (|p| >> 12)`: Lava's decay rounds toward zero.
#[inline]
pub fn trunc0(p: i64) -> i64 {
    // Branch-free |p| >> 12 with p's sign: this runs once per neuron per step.
    let s = p >> 63;
    let m = ((p ^ s) - s) >> DECAY_SHIFT;
    (m ^ s) - s
}

/// One bit-accurate LIF step for one neuron. `a_in` is what the Dense delivered this step
/// (already shifted by the weight exponent). Returns whether it spiked.
#[inline]
pub fn lif_step(u: &mut i32, v: &mut i32, a_in: i64, p: &LifParams) -> bool {
    let decayed = trunc0(*u as i64 * (DECAY_UNITY - p.du as i64 - 1)) + (a_in << ACT_SHIFT);
    // Lava wraps once (np.where), it does not reduce modulo 2^24: keep that exactly.
    let mut nu = decayed;
    if nu > MAX_UV {
        nu = decayed - 2 * MAX_UV;
    }
    if nu <= -MAX_UV {
        nu = decayed + 2 * MAX_UV;
    }
    let dv = trunc0(*v as i64 * (DECAY_UNITY - p.dv as i64));
    let mut nv = (dv + nu + p.bias).clamp(-(MAX_UV - 1), MAX_UV - 1);
    let fired = nv > (p.vth << ACT_SHIFT);
    if fired {
        nv = 0;
    }
    *u = nu as i32;
    *v = nv as i32;
    fired
}

/// Neurons per call of [`lif_step8`].
pub const LANES8: usize = 8;

/// `sign(y) * ((|y| * k) >> 12)` in 32-bit arithmetic, for `|y| < 2^23` and `k <= 4096`:
/// [`trunc0`]`(y * k)` with the product split at bit 12 (`|y| = h 2^12 + l`, so
/// `(|y| k) >> 12 = h k + (l k >> 12)`, each term below 2^24), so that eight lanes fit
/// vector registers.
#[inline(always)]
fn trunc0_mul32(y: i32, k: i32) -> i32 {
    let s = y >> 31;
    let m = (y ^ s) - s;
    // The masks change nothing within the bounds (|y| < 2^23, so the high part is below
    // 2^11; k <= 4096): they tell the compiler that every factor fits 16 bits, so that
    // each product is one `pmaddwd` per four lanes, not an emulated 32-bit multiply.
    let k = k & 0x1fff;
    let hi = (m >> DECAY_SHIFT) & 0x7ff;
    let lo = m & (DECAY_UNITY as i32 - 1);
    let r = hi * k + ((lo * k) >> DECAY_SHIFT);
    (r ^ s) - s
}

/// A layer's [`LifParams`] as [`lif_step8`] reads them, worked out once per pass.
#[derive(Debug, Clone, Copy)]
pub struct Lif8 {
    /// Current and voltage decay factors, `4096 - du - 1` and `4096 - dv`.
    ku: i32,
    kv: i32,
    /// The weight exponent as a left and a right shift (one of them 0).
    shl: u32,
    shr: u32,
    /// `vth << 6`.
    thr: i32,
    /// Inputs with `|a| < limit` keep every intermediate within 32 bits; 0 turns
    /// [`lif_step8`] off (a weight exponent too large for any).
    limit: i32,
}

impl Lif8 {
    /// The constants of `p`.
    pub fn new(p: &LifParams) -> Lif8 {
        let (shl, shr) = (p.weight_exp.max(0) as u32, (-p.weight_exp).max(0) as u32);
        // |x << 6| < 2^26 with x = (a << shl) >> shr: then the decayed current is below
        // 2^23 + 2^26 and the voltage sum below 2^28 in magnitude.
        let limit = if shl <= 20 { 1i32 << (20 - shl) } else { 0 };
        Lif8 {
            ku: (DECAY_UNITY - p.du as i64 - 1) as i32,
            kv: (DECAY_UNITY - p.dv as i64) as i32,
            shl,
            shr,
            // vth < 2^23 (LifParams::new), so vth << 6 < 2^29.
            thr: (p.vth << ACT_SHIFT) as i32,
            limit,
        }
    }
}

/// [`lif_step`] for eight neurons at once in 32-bit lanes (the compiler's vector code),
/// each with its own bias (`bias`: `bias_mant << bias_exp`, below 2^23 in magnitude by
/// [`LifParams::new`]); `a` is the raw accumulated input (before the weight exponent)
/// and is cleared.
///
/// Returns `(fired, active)` as lane bit masks (`active`: neurons not at rest with no
/// input and no bias, those [`lif_step`] would be called for). Exactly what [`lif_step`]
/// gives lane by lane: every intermediate is kept within 32 bits, and where it could not
/// be (an input `|a| >= limit`, a current or voltage of `2^23` or more in magnitude) the
/// function changes nothing and returns `None`, for the caller to step the lanes one by
/// one. A lane at rest with no input and no bias stays at rest, as [`lif_step`] is not
/// called for it.
#[inline(always)]
pub fn lif_step8(
    a: &mut [i32; LANES8],
    u: &mut [i32; LANES8],
    v: &mut [i32; LANES8],
    bias: &[i32; LANES8],
    k: &Lif8,
) -> Option<(u32, u32)> {
    const M: i32 = MAX_UV as i32;
    let mut ok = true;
    for j in 0..LANES8 {
        ok &= (a[j] > -k.limit) & (a[j] < k.limit) & (u[j] > -M) & (u[j] < M);
        ok &= (v[j] > -M) & (v[j] < M);
    }
    if !ok {
        return None;
    }
    let mut fired = [false; LANES8];
    let mut active = [false; LANES8];
    for j in 0..LANES8 {
        active[j] = (a[j] | u[j] | v[j] | bias[j]) != 0;
        let x = (a[j] << k.shl) >> k.shr;
        let decayed = trunc0_mul32(u[j], k.ku) + (x << ACT_SHIFT);
        // Lava wraps once (see lif_step): above M down by 2M, at or below -M up by 2M.
        let nu = if decayed > M {
            decayed - 2 * M
        } else if decayed <= -M {
            decayed + 2 * M
        } else {
            decayed
        };
        let nv = (trunc0_mul32(v[j], k.kv) + nu + bias[j]).clamp(-(M - 1), M - 1);
        fired[j] = nv > k.thr;
        u[j] = nu;
        v[j] = if fired[j] { 0 } else { nv };
        a[j] = 0;
    }
    let mut f = 0u32;
    let mut act = 0u32;
    for j in 0..LANES8 {
        f |= (fired[j] as u32) << j;
        act |= (active[j] as u32) << j;
    }
    Some((f, act))
}

/// [`lif_step8`] in AVX2 intrinsics (`pulp`'s token: the CPU has AVX2, checked at run
/// time), the same integers lane by lane: one 256-bit register per array, 32-bit multiplies
/// (`vpmulld`), and the range check and the lane masks as sign-bit masks (`vmovmskps`),
/// where the compiler's code for [`lif_step8`] packs booleans byte by byte.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub fn lif_step8_avx2(
    simd: pulp::x86::V3,
    a: &mut [i32; LANES8],
    u: &mut [i32; LANES8],
    v: &mut [i32; LANES8],
    bias: &[i32; LANES8],
    k: &Lif8,
) -> Option<(u32, u32)> {
    use std::arch::x86_64::__m256i;
    const M: i32 = MAX_UV as i32;
    let (x2, x1) = (simd.avx2, simd.avx);
    let (va, vu, vv, vb): (__m256i, __m256i, __m256i, __m256i) = (
        pulp::cast(*a),
        pulp::cast(*u),
        pulp::cast(*v),
        pulp::cast(*bias),
    );
    let mask = |m: __m256i| sign_mask8(simd, m);
    // |a| < limit, |u| < M and |v| < M, each as `bound - 1 - |x| >= 0` (wrapping: |i32::MIN|
    // stays negative and fails too): a sign bit in any lane sends the block to the scalar path.
    let lim = x1._mm256_set1_epi32(k.limit.wrapping_sub(1));
    let m1 = x1._mm256_set1_epi32(M - 1);
    let bad = x2._mm256_or_si256(
        x2._mm256_sub_epi32(lim, x2._mm256_abs_epi32(va)),
        x2._mm256_or_si256(
            x2._mm256_sub_epi32(m1, x2._mm256_abs_epi32(vu)),
            x2._mm256_sub_epi32(m1, x2._mm256_abs_epi32(vv)),
        ),
    );
    if mask(bad) != 0 {
        return None;
    }
    let zero = x1._mm256_setzero_si256();
    let any = x2._mm256_or_si256(x2._mm256_or_si256(va, vu), x2._mm256_or_si256(vv, vb));
    let active = !mask(x2._mm256_cmpeq_epi32(any, zero)) & 0xff;
    let decay = |y: __m256i, kk: i32| trunc0_mul32x8(simd, y, kk);
    let shl = simd.sse2._mm_cvtsi32_si128(k.shl as i32);
    let shr = simd.sse2._mm_cvtsi32_si128(k.shr as i32);
    let x = x2._mm256_sra_epi32(x2._mm256_sll_epi32(va, shl), shr);
    let decayed = x2._mm256_add_epi32(decay(vu, k.ku), x2._mm256_slli_epi32::<6>(x));
    // Lava wraps once (see lif_step): above M down by 2M, at or below -M up by 2M.
    let two_m = x1._mm256_set1_epi32(2 * M);
    let over = x2._mm256_cmpgt_epi32(decayed, x1._mm256_set1_epi32(M));
    let under = x2._mm256_cmpgt_epi32(x1._mm256_set1_epi32(1 - M), decayed);
    let nu = x2._mm256_add_epi32(
        x2._mm256_sub_epi32(decayed, x2._mm256_and_si256(over, two_m)),
        x2._mm256_and_si256(under, two_m),
    );
    let sum = x2._mm256_add_epi32(x2._mm256_add_epi32(decay(vv, k.kv), nu), vb);
    let nv = x2._mm256_min_epi32(x2._mm256_max_epi32(sum, x1._mm256_set1_epi32(1 - M)), m1);
    let fired = x2._mm256_cmpgt_epi32(nv, x1._mm256_set1_epi32(k.thr));
    *u = pulp::cast(nu);
    *v = pulp::cast(x2._mm256_andnot_si256(fired, nv));
    *a = [0; LANES8];
    Some((mask(fired), active))
}

/// The sign bits of the eight lanes of `m` as a lane mask.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn sign_mask8(simd: pulp::x86::V3, m: std::arch::x86_64::__m256i) -> u32 {
    let f: std::arch::x86_64::__m256 = pulp::cast(m);
    simd.avx._mm256_movemask_ps(f) as u32
}

/// [`trunc0_mul32`] on eight lanes (`|y| < 2^23`, `k <= 4096`): `|y|` split at bit 12, each
/// partial product below 2^24.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn trunc0_mul32x8(
    simd: pulp::x86::V3,
    y: std::arch::x86_64::__m256i,
    k: i32,
) -> std::arch::x86_64::__m256i {
    let x2 = simd.avx2;
    let k = simd.avx._mm256_set1_epi32(k);
    let s = x2._mm256_srai_epi32::<31>(y);
    let m = x2._mm256_abs_epi32(y);
    let hi = x2._mm256_mullo_epi32(x2._mm256_srli_epi32::<12>(m), k);
    let low12 = simd.avx._mm256_set1_epi32(DECAY_UNITY as i32 - 1);
    let lo = x2._mm256_mullo_epi32(x2._mm256_and_si256(m, low12), k);
    let r = x2._mm256_add_epi32(hi, x2._mm256_srli_epi32::<12>(lo));
    x2._mm256_sub_epi32(x2._mm256_xor_si256(r, s), s)
}

/// How Lava's Dense encodes a weight matrix, decided from its signs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignMode {
    /// All weights >= 0.
    Excitatory,
    /// All weights <= 0.
    Inhibitory,
    /// Both signs.
    Mixed,
}

/// Lava's sign mode of a weight matrix (all zero counts as excitatory).
pub fn sign_mode(w: &[i32]) -> SignMode {
    if w.iter().all(|&x| x >= 0) {
        SignMode::Excitatory
    } else if w.iter().all(|&x| x <= 0) {
        SignMode::Inhibitory
    } else {
        SignMode::Mixed
    }
}

/// Lava's Dense weight encoding: clip by sign mode, then drop the low bits that
/// `num_weight_bits` cannot hold: `shift = 8 - bits + mixed`, `W = (W >> shift) << shift`,
/// an all-negative (inhibitory) matrix by its magnitudes, `W = -((-W >> shift) << shift)`
/// (rounding toward zero where the mixed mode's shift rounds toward minus infinity:
/// `truncate_weights` negates inhibitory weights around the shift; probed on Lava 0.10.0,
/// -200 at 4 bits is -192 there, not -208).
pub fn encode_weights(w: &mut [i32], num_weight_bits: u32) -> Result<SignMode, String> {
    let mode = sign_mode(w);
    let (lo, hi, mixed) = match mode {
        SignMode::Mixed => (-256, 255, 1),
        SignMode::Excitatory => (0, 255, 0),
        SignMode::Inhibitory => (-255, 0, 0),
    };
    let shift = 8 + mixed - num_weight_bits as i32;
    if !(0..=8).contains(&shift) {
        return Err(format!(
            "{num_weight_bits}-bit weights cannot be encoded ({mode:?} sign mode)"
        ));
    }
    if mode == SignMode::Inhibitory {
        for x in w.iter_mut() {
            *x = -((-(*x).clamp(lo, hi) >> shift) << shift);
        }
    } else {
        for x in w.iter_mut() {
            *x = ((*x).clamp(lo, hi) >> shift) << shift;
        }
    }
    Ok(mode)
}

/// The largest weight magnitude a Loihi synapse holds: 8 bits of mantissa and a sign, as
/// Lava's Dense clips mixed-sign weights to `[-256, 255]`.
const CONV_W_MIN: i32 = -256;
const CONV_W_MAX: i32 = 255;

/// Lava's fixed-point Conv kernel, probed on Lava 0.10.0 (`PyConvModelFixed`,
/// `lava/proc/conv/models.py`): unlike Dense, it neither clips by sign mode nor drops the
/// low bits that `num_weight_bits` cannot hold; the kernel is used as given (an odd weight
/// stays odd), so this only checks it. `w` holds `w.len() / fan_in` output channels of
/// `fan_in` weights each.
///
/// Refused, with the reason: a weight outside `[-256, 255]` (Lava would use it as given, a
/// Loihi synapse cannot hold it), and a kernel one of whose sums can reach `2^23` in
/// magnitude: Lava's Conv wraps its accumulator to 24 bits (`signed_clamp(x, bits=24)`),
/// which the engine does not model.
pub fn check_conv_weights(w: &[i32], fan_in: usize) -> Result<(), String> {
    if let Some(&x) = w.iter().find(|&&x| !(CONV_W_MIN..=CONV_W_MAX).contains(&x)) {
        return Err(format!(
            "convolution weight {x} outside [{CONV_W_MIN}, {CONV_W_MAX}] (Lava's Conv uses \
             weights as given, a Loihi synapse holds 8 bits and a sign)"
        ));
    }
    for (o, row) in w.chunks(fan_in.max(1)).enumerate() {
        let worst: i64 = row.iter().map(|&x| i64::from(x).abs()).sum();
        if worst >= MAX_UV {
            return Err(format!(
                "output channel {o}'s kernel sums up to {worst} in magnitude, beyond the \
                 24-bit accumulator that Lava's Conv wraps (not modelled)"
            ));
        }
    }
    Ok(())
}

/// Applies the Dense weight exponent to an accumulated activation (arithmetic shift).
#[inline]
pub fn weight_exp_shift(a: i64, exp: i32) -> i64 {
    if exp >= 0 {
        a << exp
    } else {
        a >> (-exp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(du: u32, dv: u32, vth: i64) -> LifParams {
        LifParams::new(du, dv, vth, 0, 0, 0).unwrap()
    }

    /// A splitmix64 stream: test inputs without a dependency.
    fn mix(x: &mut u64) -> u64 {
        *x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = *x;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    #[test]
    fn lif_step8_equals_lif_step_lane_by_lane() {
        let mut r = 7u64;
        let mut fast = 0;
        for case in 0..20_000 {
            let du = [0, 1, 2047, 4094, 4095][case % 5] as u32;
            let dv = [0, 205, 4095, 4096][(case / 5) % 4] as u32;
            let exp = [-3, 0, 0, 2, 6, 21][(case / 20) % 6];
            let vth = (mix(&mut r) % (1 << 17)) as i64;
            let p = LifParams::new(du, dv, vth, 0, 0, exp).unwrap();
            let k = Lif8::new(&p);
            // Magnitudes from tiny to beyond the 32-bit limits, some lanes at rest.
            let pick = |r: &mut u64| -> i32 {
                let bits = if mix(r).is_multiple_of(8) {
                    mix(r) % 28
                } else {
                    mix(r) % 18
                };
                let m = (mix(r) % (1u64 << bits)) as i64;
                let v = if mix(r).is_multiple_of(2) { m } else { -m };
                if mix(r).is_multiple_of(3) {
                    0
                } else {
                    v as i32
                }
            };
            let mut a = [0; LANES8];
            let mut u = [0; LANES8];
            let mut v = [0; LANES8];
            let mut b = [0; LANES8];
            for j in 0..LANES8 {
                a[j] = pick(&mut r);
                u[j] = pick(&mut r);
                v[j] = pick(&mut r).clamp(-(MAX_UV as i32 - 1), MAX_UV as i32 - 1);
                b[j] = if case % 7 == 0 {
                    pick(&mut r) % (1 << 20)
                } else {
                    0
                };
            }
            // Now and then a lane at the ends of i32 (refused: beyond every bound).
            if case % 97 == 0 {
                a[case % LANES8] = i32::MIN;
            }
            if case % 89 == 0 {
                u[(case / 3) % LANES8] = if case % 2 == 0 { i32::MAX } else { i32::MIN };
            }
            let (mut a2, mut u2, mut v2) = (a, u, v);
            let got = lif_step8(&mut a2, &mut u2, &mut v2, &b, &k);
            // The AVX2 kernel where this CPU has it: the same answer and the same state.
            #[cfg(target_arch = "x86_64")]
            if let Some(simd) = pulp::x86::V3::try_new() {
                let (mut a3, mut u3, mut v3) = (a, u, v);
                let got3 =
                    simd.vectorize(|| lif_step8_avx2(simd, &mut a3, &mut u3, &mut v3, &b, &k));
                assert_eq!(got3, got, "AVX2, case {case}: a {a:?} u {u:?} v {v:?}");
                assert_eq!((a3, u3, v3), (a2, u2, v2), "AVX2, case {case}");
            }
            let mut want = (0u32, 0u32);
            let (mut u1, mut v1) = (u, v);
            for j in 0..LANES8 {
                if (a[j] | u[j] | v[j]) == 0 && b[j] == 0 {
                    continue;
                }
                want.1 |= 1 << j;
                let pj = LifParams {
                    bias: b[j] as i64,
                    ..p
                };
                if lif_step(
                    &mut u1[j],
                    &mut v1[j],
                    weight_exp_shift(a[j] as i64, exp),
                    &pj,
                ) {
                    want.0 |= 1 << j;
                }
            }
            match got {
                Some(g) => {
                    fast += 1;
                    assert_eq!(g, want, "case {case}: a {a:?} u {u:?} v {v:?}");
                    assert_eq!((u2, v2, a2), (u1, v1, [0; LANES8]), "case {case}");
                }
                // Refused: nothing touched.
                None => assert_eq!((a2, u2, v2), (a, u, v)),
            }
        }
        // Most cases take the 32-bit path, so the comparison above is not vacuous.
        assert!(fast > 3_000, "{fast}");
    }

    #[test]
    fn trunc0_rounds_toward_zero() {
        assert_eq!(trunc0(4095), 0);
        assert_eq!(trunc0(-4095), 0);
        assert_eq!(trunc0(8193), 2);
        assert_eq!(trunc0(-8193), -2);
    }

    #[test]
    fn lif_by_hand() {
        // du = 4095: current fully replaced each step; dv = 205 (round(0.05 * 4096)).
        let p = params(4095, 205, 16);
        let (mut u, mut v) = (0, 0);
        // a = 10: u = 640, v = 0 + 640 = 640 <= 1024: no spike.
        assert!(!lif_step(&mut u, &mut v, 10, &p));
        assert_eq!((u, v), (640, 640));
        // a = 10 again: u = 640, v = trunc0(640 * 3891) = 2490240 >> 12 = 607; 607 + 640 = 1247
        assert!(lif_step(&mut u, &mut v, 10, &p));
        assert_eq!((u, v), (640, 0));
        // Negative decay rounds toward zero: v = -1000 -> trunc0(-1000 * 3891) = -949.
        let (mut u, mut v) = (0, -1000);
        assert!(!lif_step(&mut u, &mut v, 0, &p));
        assert_eq!(v, -949);
    }

    #[test]
    fn lif_current_decay_uses_du_plus_one() {
        // du = 2047: factor 4096 - 2048 = 2048, i.e. exactly half.
        let p = params(2047, 4096, 1 << 16);
        let (mut u, mut v) = (1001, 0);
        lif_step(&mut u, &mut v, 0, &p);
        assert_eq!(u, 500);
        assert_eq!(v, 500); // dv = 4096 forgets v; new u enters v in the same step
    }

    #[test]
    fn u_wraps_and_v_clips_at_24_bits() {
        let p = params(4095, 0, (1 << 23) - 1);
        let (mut u, mut v) = (0, 0);
        // a << 6 = 2^23 + 64 > 2^23: wraps to 64 - 2^23.
        lif_step(&mut u, &mut v, (1 << 17) + 1, &p);
        assert_eq!(u, 64 - (1 << 23));
        let (mut u, mut v) = (0, (1 << 23) - 10);
        lif_step(&mut u, &mut v, (1 << 16) - 1, &p); // u = 2^22 - 64: v would overflow
        assert_eq!(v, (1 << 23) - 1);
    }

    #[test]
    fn threshold_is_strict() {
        let p = params(4095, 4096, 1);
        let (mut u, mut v) = (0, 0);
        assert!(!lif_step(&mut u, &mut v, 1, &p)); // v = 64 == vth << 6: no spike
        let (mut u, mut v) = (0, 0);
        assert!(lif_step(&mut u, &mut v, 2, &p));
    }

    #[test]
    fn dense_encoding_by_sign_mode() {
        let mut w = vec![3, -3, 300, -300, 255];
        assert_eq!(encode_weights(&mut w, 8).unwrap(), SignMode::Mixed);
        assert_eq!(w, vec![2, -4, 254, -256, 254]);
        let mut w = vec![3, 300, 0];
        assert_eq!(encode_weights(&mut w, 8).unwrap(), SignMode::Excitatory);
        assert_eq!(w, vec![3, 255, 0]);
        let mut w = vec![-3, -300];
        assert_eq!(encode_weights(&mut w, 6).unwrap(), SignMode::Inhibitory);
        // shift 2 on the magnitudes (Lava 0.10.0's truncate_weights): 3 >> 2 = 0 -> 0;
        // clip to -255, 255 >> 2 = 63 -> -252.
        assert_eq!(w, vec![0, -252]);
        // Mixed keeps the arithmetic shift: -3 >> 2 = -1 -> -4 at 7 bits (shift 2).
        let mut w = vec![-3, 5];
        encode_weights(&mut w, 7).unwrap();
        assert_eq!(w, vec![-4, 4]);
        assert!(encode_weights(&mut [1, -1], 10).is_err());
    }

    #[test]
    fn conv_weights_are_checked_not_encoded() {
        // Odd and extreme values pass untouched (Lava's Conv does not truncate).
        assert!(check_conv_weights(&[3, -3, 255, -256, 1], 5).is_ok());
        assert!(check_conv_weights(&[256], 1).unwrap_err().contains("256"));
        assert!(check_conv_weights(&[-257], 1).is_err());
        // One channel of 2^15 weights of 255 sums to 8,355,840 < 2^23; 256 more pass it.
        let w = vec![255; 1 << 15];
        assert!(check_conv_weights(&w, 1 << 15).is_ok());
        let mut w2 = w.clone();
        w2.extend([255; 256]);
        let e = check_conv_weights(&w2, w2.len()).unwrap_err();
        assert!(e.contains("24-bit"), "{e}");
        // The same weights split into two channels fit.
        assert!(check_conv_weights(&w2, w2.len() / 2).is_ok());
    }

    #[test]
    fn parameters_out_of_range_are_errors() {
        assert!(LifParams::new(4096, 0, 1, 0, 0, 0).is_err());
        assert!(LifParams::new(0, 0, 1, 1 << 20, 4, 0).is_err());
        assert!(LifParams::new(0, 0, 1, i64::MAX, 24, 0).is_err());
        assert_eq!(LifParams::new(0, 0, 1, -3, 4, 0).unwrap().bias, -48);
    }

    #[test]
    fn weight_exponent_shifts_the_sum() {
        assert_eq!(weight_exp_shift(5, 2), 20);
        assert_eq!(weight_exp_shift(-5, -1), -3);
    }
}

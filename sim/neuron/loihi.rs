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
/// `num_weight_bits` cannot hold: `shift = 8 - bits + mixed`, `W = (W >> shift) << shift`.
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
    for x in w.iter_mut() {
        *x = ((*x).clamp(lo, hi) >> shift) << shift;
    }
    Ok(mode)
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
        // shift 2: -3 >> 2 = -1 -> -4; clip -255 >> 2 = -64 -> -256
        assert_eq!(w, vec![-4, -256]);
        assert!(encode_weights(&mut [1, -1], 10).is_err());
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

//! DynapCNN / Speck arithmetic: sinabs `discretize.py` quantisation and the integrate-and-fire
//! neuron, in the chip's one-spike-per-event rule and sinabs's multi-spike time-stepped rule.

use crate::model::Reset;

/// Bits of a weight or bias word.
pub const WEIGHT_BITS: u32 = 8;
/// Bits of the membrane state and threshold.
pub const STATE_BITS: u32 = 16;

const STATE_MAX: i32 = (1 << (STATE_BITS - 1)) - 1;
const STATE_MIN: i32 = -(1 << (STATE_BITS - 1));

/// sinabs `determine_discretization_scale`: the factor that brings `[min, max]` to the edge
/// of a signed `bits`-bit range.
///
/// Computed in `f32` as torch does, so that rounding agrees with sinabs bit for bit. All-zero
/// values give an infinite scale (they never limit the layer's scale).
///
/// sinabs writes `abs(max_val_disc / max_val_obj)`, a Python number divided by a 0-d tensor:
/// torch's `Tensor.__rtruediv__` computes that as `reciprocal(tensor) * number`, two f32
/// roundings, not one division. The two differ by an ulp for about one weight in five
/// (probed on sinabs 3.1.3 / torch: max |w| = 0.024999989 gives 5080.0024, not 5080.0020),
/// and where a weight times the scale lies within an ulp of a half, the integer differs.
pub fn discretization_scale(min: f32, max: f32, bits: u32) -> f32 {
    let max_disc = ((1i64 << (bits - 1)) - 1) as f32;
    let min_disc = -((1i64 << (bits - 1)) as f32);
    let ratio = (min_disc / max_disc).abs();
    if min.abs() <= max.abs() * ratio {
        ((1.0 / max) * max_disc).abs()
    } else {
        ((1.0 / min) * min_disc).abs()
    }
}

fn min_max(v: &[f32]) -> (f32, f32) {
    v.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

/// Quantised integrate-and-fire parameters of one layer (integers on the chip's scale).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IfParams {
    /// Threshold (>= 1).
    pub threshold: i32,
    /// Lower bound of the membrane potential.
    pub min_v: i32,
    /// Reset rule after a spike.
    pub reset: Reset,
    /// sinabs multi-spike (`floor(v / thr)` spikes per step) rather than at most one per step.
    pub multi_spike: bool,
}

/// A layer after `discretize.py`: integer weights, biases and neuron parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Quantized {
    /// The one scale applied to weights, biases and state.
    pub scale: f32,
    /// Integer weights, same layout as the input.
    pub weight: Vec<i32>,
    /// Integer biases (empty when the layer has none).
    pub bias: Vec<i32>,
    /// Integer threshold and minimum potential.
    pub params: IfParams,
}

/// Quantises one layer as sinabs `discretize_conv_spike_` does: one scale per layer, the
/// smallest of the weight (8-bit), bias (8-bit) and `[min_v, threshold]` (16-bit) scales; every
/// value multiplied by it and rounded half to even.
///
/// With `min_v = None` sinabs inserts `-2^15` before scaling (which caps the scale at 1).
pub fn quantize(
    weight: &[f32],
    bias: Option<&[f32]>,
    threshold: f64,
    min_v: Option<f64>,
    reset: Reset,
    multi_spike: bool,
) -> Result<Quantized, String> {
    let (wlo, whi) = min_max(weight);
    let mut scale = if weight.is_empty() {
        f32::INFINITY
    } else {
        discretization_scale(wlo, whi, WEIGHT_BITS)
    };
    if let Some(b) = bias.filter(|b| !b.is_empty()) {
        let (blo, bhi) = min_max(b);
        scale = scale.min(discretization_scale(blo, bhi, WEIGHT_BITS));
    }
    let thr_low = min_v.map(|m| m as f32).unwrap_or(STATE_MIN as f32);
    let thr_high = threshold as f32;
    scale = scale.min(discretization_scale(
        thr_low.min(thr_high),
        thr_low.max(thr_high),
        STATE_BITS,
    ));
    if !scale.is_finite() || scale <= 0.0 {
        return Err(format!("no finite quantisation scale (scale = {scale})"));
    }
    let q = |x: f32| (x * scale).round_ties_even();
    let weight: Vec<i32> = weight.iter().map(|&w| q(w) as i32).collect();
    let bias: Vec<i32> = bias
        .map(|b| b.iter().map(|&x| q(x) as i32).collect())
        .unwrap_or_default();
    let thr = q(thr_high);
    if thr < 1.0 {
        return Err(format!(
            "threshold {threshold} quantises to {thr} at scale {scale}; it must be at least 1"
        ));
    }
    let params = IfParams {
        threshold: thr as i32,
        min_v: (q(thr_low) as i32).clamp(STATE_MIN, STATE_MAX),
        reset,
        multi_spike,
    };
    Ok(Quantized {
        scale,
        weight,
        bias,
        params,
    })
}

/// Adds `x` to a 16-bit state, saturating.
///
/// ASSUMPTION: the chip's overflow behaviour is not published; saturation is the benign
/// choice and both the engine and the dense reference use this same function.
#[inline]
pub fn add_state(v: i32, x: i32) -> i32 {
    v.saturating_add(x).clamp(STATE_MIN, STATE_MAX)
}

/// sinabs's time-stepped rule for one neuron and one step: `v += input`;
/// `n = floor(v / thr)` if `v > 0` (capped at 1 unless multi-spike); reset; `v = max(v, min_v)`.
/// Returns the number of spikes.
#[inline]
pub fn step(v: &mut i32, input: i32, p: &IfParams) -> u32 {
    let mut x = add_state(*v, input);
    let mut n = if x > 0 { x / p.threshold } else { 0 };
    if !p.multi_spike {
        n = n.min(1);
    }
    if n > 0 {
        x = match p.reset {
            Reset::Subtract => x - n * p.threshold,
            Reset::Zero => 0,
        };
    }
    *v = x.max(p.min_v);
    n as u32
}

/// Slow-clock ticks in each of an inference's `steps` steps (sinabs rule with leak): see
/// [`ticks_in_step`].
pub fn slow_clock_ticks(origin: u64, window: u64, period: u64, steps: usize) -> Vec<u64> {
    (0..steps)
        .map(|s| ticks_in_step(origin, window, period, s, steps))
        .collect()
}

/// Slow-clock ticks in step `step` of `steps` (sinabs rule with leak): the inference
/// covers `window` ps of stream time from `origin`, step `s` the slice
/// `[origin + s x window / steps, origin + (s + 1) x window / steps)`, as sinabs's time bins
/// divide a frame; the ticks fall at `k x period`, `k >= 1` (the chip rule's tick times).
pub fn ticks_in_step(origin: u64, window: u64, period: u64, step: usize, steps: usize) -> u64 {
    // Ticks strictly before real time `t`.
    let before = |t: u64| -> u64 {
        if period == 0 || t == 0 {
            0
        } else {
            t.div_ceil(period) - 1
        }
    };
    let n = steps.max(1) as u128;
    let bound = |s: usize| origin + (s as u128 * window as u128 / n) as u64;
    before(bound(step + 1)) - before(bound(step))
}

/// What `ticks` slow-clock ticks add to a neuron of a leaking layer with bias `bias`
/// (sinabs rule: the bias once per tick instead of once per step), saturated to `i32`.
#[inline]
pub fn leak_input(bias: i32, ticks: u64) -> i32 {
    (bias as i64 * ticks.min(u32::MAX as u64) as i64).clamp(i32::MIN as i64, i32::MAX as i64) as i32
}

/// The chip's rule for one arriving event at one target neuron: `v += w`; at most one spike
/// however far above threshold (the surplus stays with subtractive reset); `v = max(v, min_v)`.
#[inline]
pub fn event(v: &mut i32, w: i32, p: &IfParams) -> bool {
    // A 16-bit state plus an 8-bit weight cannot overflow i32: clamp only.
    let mut x = (*v + w).clamp(STATE_MIN, STATE_MAX);
    let fired = x >= p.threshold;
    if fired {
        x = match p.reset {
            Reset::Subtract => x - p.threshold,
            Reset::Zero => 0,
        };
    }
    *v = x.max(p.min_v);
    fired
}

/// Where a row kernel ([`Rule16::row`]) puts the indices of the neurons that fire, in order.
pub trait SpikeSink {
    /// Appends neuron `q`.
    fn push(&mut self, q: u32);
}

impl SpikeSink for Vec<u32> {
    #[inline(always)]
    fn push(&mut self, q: u32) {
        Vec::push(self, q);
    }
}

/// Neurons per block of [`Rule16::row`]: one SSE vector of 16-bit words.
pub const LANES: usize = 8;

/// Words of slack past the end of a chip-rule state or weight table: the widest row kernel's
/// block (16 words, one AVX2 vector, in the engine's chip rule) reads up to that far past
/// a row's last neuron, masked off. At least [`LANES`].
pub const ROW_SLACK: usize = 16;

/// `LIVE[j]`: all ones in the first `j` lanes. A table rather than `k < j` per lane, which the
/// compiler widens to 64-bit compares that SSE2 lacks.
const LIVE: [[i16; LANES]; LANES + 1] = {
    let mut t = [[0; LANES]; LANES + 1];
    let mut j = 0;
    while j <= LANES {
        let mut k = 0;
        while k < j {
            t[j][k] = -1;
            k += 1;
        }
        j += 1;
    }
    t
};

/// The chip's rule ([`event`]) in its own 16-bit words, with the constants of one layer
/// worked out once: eight neurons per SSE vector, and `v + w` clamped to the state's range
/// is a saturating 16-bit add.
#[derive(Debug, Clone, Copy)]
pub struct Rule16 {
    // Each constant is stored broadcast to a whole vector: rows are short (often 12
    // neurons), and broadcasting five constants per row was a third of a row's work.
    thr: [i16; LANES],
    /// All ones, or 0 when the threshold lies above the state's range (never reached).
    fire: [i16; LANES],
    min_v: [i16; LANES],
    /// What a spike subtracts, and the mask kept of the difference (0 for a zero reset).
    sub: [i16; LANES],
    keep: [i16; LANES],
}

impl Rule16 {
    /// The rule of `p`.
    pub fn new(p: &IfParams) -> Rule16 {
        let thr = p.threshold.clamp(STATE_MIN, STATE_MAX) as i16;
        let (sub, keep) = match p.reset {
            Reset::Subtract => (thr, -1),
            Reset::Zero => (0, 0),
        };
        Rule16 {
            thr: [thr; LANES],
            fire: [if p.threshold > STATE_MAX { 0 } else { -1 }; LANES],
            min_v: [p.min_v.clamp(STATE_MIN, STATE_MAX) as i16; LANES],
            sub: [sub; LANES],
            keep: [keep; LANES],
        }
    }

    /// The rule's constants, one lane each: `(threshold, fire mask, min_v, what a spike
    /// subtracts, mask kept of the difference)`, as [`Self::row`] applies them (for kernels
    /// of other widths).
    pub fn lanes(&self) -> (i16, i16, i16, i16, i16) {
        (
            self.thr[0],
            self.fire[0],
            self.min_v[0],
            self.sub[0],
            self.keep[0],
        )
    }

    /// One event reaching the first `len` neurons of `v`, with weights `w`; pushes the
    /// index (plus `base`) of each neuron that fires to `spk`, in order. Same results as
    /// [`event`] per neuron.
    ///
    /// `v` and `w` must hold `len` rounded up to [`LANES`]: the last, partial block is a
    /// whole vector with the lanes past `len` masked off and left as they were (no scalar
    /// tail). Each block is updated branch-free; only a block with a spike goes back over
    /// its lanes.
    #[inline(always)]
    pub fn row<S: SpikeSink>(&self, v: &mut [i16], w: &[i16], len: usize, base: u32, spk: &mut S) {
        let (full, tail) = (len / LANES, len % LANES);
        let n = (full + (tail > 0) as usize) * LANES;
        // One bounds check for the whole row; the blocks below iterate within it.
        let (v, w) = (&mut v[..n], &w[..n]);
        // As arrays of whole blocks: one counter for both (zipped chunk iterators checked
        // each for its end at every block).
        let (vb, _) = v.as_chunks_mut::<LANES>();
        let (wb, _) = w.as_chunks::<LANES>();
        let mut o = base;
        // Whole blocks need no lane mask: the compiler drops the all-ones masking.
        for (x, wi) in vb[..full].iter_mut().zip(&wb[..full]) {
            self.block(x, wi, &LIVE[LANES], o, spk);
            o += LANES as u32;
        }
        // The partial block, when there is one, is the last.
        if let (true, Some(x), Some(wi)) = (tail > 0, vb.last_mut(), wb.last()) {
            self.block(x, wi, &LIVE[tail], o, spk);
        }
    }

    /// The rule on one block of [`LANES`] neurons, lanes where `live` is 0 left as they
    /// were; the firing ones are pushed as `base + lane`.
    #[inline(always)]
    fn block<S: SpikeSink>(
        &self,
        x: &mut [i16; LANES],
        wi: &[i16; LANES],
        live: &[i16; LANES],
        base: u32,
        spk: &mut S,
    ) {
        let mut y = [0i16; LANES];
        let mut m = [0i16; LANES];
        for k in 0..LANES {
            let on = live[k];
            let s = x[k].saturating_add(wi[k]);
            let f = -((s >= self.thr[k]) as i16) & self.fire[k] & on;
            let r =
                ((s & !f) | (s.wrapping_sub(self.sub[k]) & self.keep[k] & f)).max(self.min_v[k]);
            y[k] = (r & on) | (x[k] & !on);
            m[k] = f;
        }
        *x = y;
        if m.iter().any(|&f| f != 0) {
            spikes_of(&m, base, spk);
        }
    }
}

/// Pushes `base + k` for each lane `k` of `m` that is set: out of line, because spikes are
/// rare and the unrolled lanes would crowd the hot loop out of its caller.
#[cold]
#[inline(never)]
fn spikes_of<S: SpikeSink>(m: &[i16; LANES], base: u32, spk: &mut S) {
    for (k, &f) in m.iter().enumerate() {
        if f != 0 {
            spk.push(base + k as u32);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(thr: i32, min_v: i32, reset: Reset) -> IfParams {
        IfParams {
            threshold: thr,
            min_v,
            reset,
            multi_spike: true,
        }
    }

    #[test]
    fn scale_picks_the_binding_side() {
        // max 0.5 -> 127 / 0.5 = 254; min -1.0 -> 128 / 1 = 128 (negative side binds).
        assert_eq!(discretization_scale(-1.0, 0.5, 8), 128.0);
        assert_eq!(discretization_scale(-0.5, 1.0, 8), 127.0);
        // |min| = 128/127 |max| still counts as the positive side.
        assert_eq!(discretization_scale(-128.0, 127.0, 8), 1.0);
    }

    #[test]
    fn quantize_rounds_half_to_even_at_one_layer_scale() {
        // weights bind: max 1.0 -> scale 127; threshold 1.0 -> 127, min_v -1 -> -127.
        let q = quantize(
            &[1.0, -0.5, 0.25],
            None,
            1.0,
            Some(-1.0),
            Reset::Subtract,
            true,
        )
        .unwrap();
        assert_eq!(q.scale, 127.0);
        // -0.5 * 127 = -63.5 -> -64 (even); 0.25 * 127 = 31.75 -> 32.
        assert_eq!(q.weight, vec![127, -64, 32]);
        assert_eq!(q.params.threshold, 127);
        assert_eq!(q.params.min_v, -127);
        // Scale 2 exactly: 0.25 * 2 = 0.5 -> 0 and 0.75 * 2 = 1.5 -> 2 (ties to even).
        let q = quantize(
            &[0.25, 0.75, 63.5],
            None,
            10.0,
            Some(-10.0),
            Reset::Zero,
            true,
        )
        .unwrap();
        assert_eq!(q.scale, 2.0);
        assert_eq!(q.weight, vec![0, 2, 127]);
        assert_eq!(q.params.threshold, 20);
    }

    #[test]
    fn missing_min_v_caps_the_scale_at_one() {
        let q = quantize(&[0.01], None, 2.0, None, Reset::Subtract, true).unwrap();
        assert_eq!(q.scale, 1.0);
        assert!(quantize(&[0.01], None, 0.2, None, Reset::Subtract, true).is_err());
    }

    #[test]
    fn multi_spike_step() {
        let pr = p(10, -5, Reset::Subtract);
        let mut v = 3;
        assert_eq!(step(&mut v, 34, &pr), 3); // 37 -> 3 spikes, 7 left
        assert_eq!(v, 7);
        assert_eq!(step(&mut v, -30, &pr), 0); // -23 -> clamped to -5
        assert_eq!(v, -5);
        let pz = p(10, -5, Reset::Zero);
        let mut v = 0;
        assert_eq!(step(&mut v, 25, &pz), 2);
        assert_eq!(v, 0);
        let single = IfParams {
            multi_spike: false,
            ..pr
        };
        let mut v = 0;
        assert_eq!(step(&mut v, 25, &single), 1);
        assert_eq!(v, 15);
    }

    #[test]
    fn chip_rule_one_spike_per_event_keeps_surplus() {
        let pr = p(10, -100, Reset::Subtract);
        let mut v = 0;
        assert!(event(&mut v, 25, &pr)); // one spike, 15 kept
        assert_eq!(v, 15);
        assert!(event(&mut v, 0, &pr)); // surplus fires on the next event
        assert_eq!(v, 5);
        assert!(!event(&mut v, 0, &pr));
        let pz = p(10, -100, Reset::Zero);
        let mut v = 0;
        assert!(event(&mut v, 25, &pz));
        assert_eq!(v, 0);
    }

    #[test]
    fn rule16_equals_event_per_neuron() {
        let w = [127, -128, 60, 5, -1, 127, 0, 3, 100, -50, 7];
        for reset in [Reset::Subtract, Reset::Zero] {
            for (thr, min_v) in [(100, -300), (1, -32768), (32767, 0), (40000, -5), (5, 5)] {
                let pr = p(thr, min_v, reset);
                for start in [-32768, -400, -290, 0, 40, 99, 32700, 32767] {
                    let mut a: Vec<i32> = (0..w.len() as i32)
                        .map(|i| (start + 7 * i - 30).clamp(min_v, 32767))
                        .collect();
                    // Slack past the row, which the rule must leave as it is.
                    let mut b: Vec<i16> = a.iter().map(|&x| x as i16).collect();
                    b.extend([9999; 5]);
                    let mut w16: Vec<i16> = w.iter().map(|&x| x as i16).collect();
                    w16.extend([1; 5]);
                    let want: Vec<usize> = (0..w.len())
                        .filter(|&i| event(&mut a[i], w[i], &pr))
                        .collect();
                    let mut got = vec![];
                    Rule16::new(&pr).row(&mut b, &w16, w.len(), 0, &mut got);
                    let got: Vec<usize> = got.iter().map(|&i| i as usize).collect();
                    assert_eq!(b[w.len()..], [9999; 5]);
                    let b32: Vec<i32> = b[..w.len()].iter().map(|&x| x as i32).collect();
                    assert_eq!(b32, a, "thr {thr} min_v {min_v} start {start} {reset:?}");
                    assert_eq!(got, want, "thr {thr} min_v {min_v} start {start} {reset:?}");
                }
            }
        }
    }

    #[test]
    fn state_saturates_at_16_bits() {
        assert_eq!(add_state(32000, 1000), 32767);
        assert_eq!(add_state(-32000, -1000), -32768);
    }
}

//! Akida 1.0 integer arithmetic as the vendor's software backend computes it: the
//! activation formula, Fortran-order flattening and the kernel orientation per layer type.

/// Akida's quantised activation of one layer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Activation {
    /// Output bits (1, 2 or 4).
    pub act_bits: u32,
    /// `S_b = floor(16 * act_step) * 2^(4 - act_bits)`.
    pub step_b: i64,
    /// `16 * threshold`.
    pub thr16: f64,
    /// Whether [`Self::thr16`] is an integer (worked out once: `f64::fract` is a libm call
    /// on the baseline x86-64, once per neuron update otherwise).
    int_thr: bool,
    /// The output is 0 for every potential in `DOMAIN` below this one ...
    lo: i64,
    /// ... and the largest output for every potential in `DOMAIN` from this one on (the
    /// formula is monotone in the potential), so that only potentials in between divide.
    hi: i64,
}

/// Potentials whose outputs [`Activation::apply`] reads from the bounds `lo` / `hi`; outside
/// it (far beyond any layer's sums) it computes the formula.
const DOMAIN: std::ops::RangeInclusive<i64> = -(1 << 48)..=(1 << 48);

impl Activation {
    /// Derives the integer step from `act_step` and checks the widths.
    pub fn new(act_bits: u32, act_step: f64, threshold: f64) -> Result<Self, String> {
        if !(1..=4).contains(&act_bits) {
            return Err(format!("act_bits = {act_bits} outside 1..=4"));
        }
        let s = (16.0 * act_step).floor();
        if !s.is_finite() || s < 1.0 || s > (1u64 << 40) as f64 {
            return Err(format!(
                "act_step = {act_step} gives the integer step floor(16 * act_step) = {s}; it must be at least 1"
            ));
        }
        let thr16 = 16.0 * threshold;
        let mut a = Activation {
            act_bits,
            step_b: (s as i64) << (4 - act_bits),
            thr16,
            int_thr: thr16.fract() == 0.0,
            lo: *DOMAIN.start(),
            hi: DOMAIN.end() + 1,
        };
        a.lo = a.first_at_least(1);
        a.hi = a.first_at_least(a.max_out());
        Ok(a)
    }

    /// The smallest potential in [`DOMAIN`] whose output is at least `k` (one past its end if
    /// none): a bisection over [`Self::formula`], which never decreases as the potential
    /// grows (`16 p - thr16`, its division by `S_b > 0`, the ceiling and the clip are each
    /// monotone, also as rounded in `f64`).
    fn first_at_least(&self, k: i64) -> i64 {
        let (mut lo, mut hi) = (*DOMAIN.start(), *DOMAIN.end());
        if self.formula(hi) < k {
            return hi + 1;
        }
        if self.formula(lo) >= k {
            return lo;
        }
        // formula(lo) < k <= formula(hi)
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if self.formula(mid) >= k {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        hi
    }

    /// Largest output value.
    pub fn max_out(&self) -> i64 {
        (1 << self.act_bits) - 1
    }

    /// `clip(ceil(16 * (p - threshold) / S_b), 0, 2^act_bits - 1)`.
    #[inline]
    pub fn apply(&self, p: i64) -> i64 {
        if DOMAIN.contains(&p) {
            // Most potentials sit below the threshold or above the top step: decided by
            // two comparisons, the same outputs as the formula (see `first_at_least`).
            if p < self.lo {
                return 0;
            }
            if p >= self.hi {
                return self.max_out();
            }
        }
        self.formula(p)
    }

    /// Whether [`Self::apply`] gives 0 for `p` by its first test alone (most potentials of a
    /// layer sit below the threshold): for a caller that skips those neurons outright.
    #[inline]
    pub fn below(&self, p: i64) -> bool {
        p < self.lo && p >= *DOMAIN.start()
    }

    /// [`Self::apply`] for a potential that [`Self::below`] has passed.
    #[inline]
    pub fn apply_above(&self, p: i64) -> i64 {
        if p >= self.hi && p <= *DOMAIN.end() {
            return self.max_out();
        }
        self.formula(p)
    }

    /// [`Self::apply`]'s formula, computed.
    #[inline]
    fn formula(&self, p: i64) -> i64 {
        let q = if self.int_thr {
            // Integer threshold: exact integer ceiling division.
            // The clip decided without a division where it can be (most potentials sit
            // below the threshold or above the top step); the ceiling of a positive
            // quotient otherwise. `step_b >= 1` (see `new`).
            let num = 16 * p - self.thr16 as i64;
            let top = self.max_out();
            if num <= 0 {
                return 0;
            }
            if num > (top - 1) * self.step_b {
                return top;
            }
            (num + self.step_b - 1) / self.step_b
        } else {
            ((16.0 * p as f64 - self.thr16) / self.step_b as f64).ceil() as i64
        };
        q.clamp(0, self.max_out())
    }
}

/// Akida's flattening of an `(X, Y, C)` map: `x + X * (y + Y * c)`.
#[inline]
pub fn fortran_index(c: usize, y: usize, x: usize, height: usize, width: usize) -> usize {
    x + width * (y + height * c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn activation_formula_by_hand() {
        // act_step 1.0, 4 bits: S = 16, S_b = 16; thr 0: out = ceil(p) clipped to 0..15.
        let a = Activation::new(4, 1.0, 0.0).unwrap();
        assert_eq!(a.step_b, 16);
        assert_eq!(a.apply(3), 3);
        assert_eq!(a.apply(-2), 0);
        assert_eq!(a.apply(40), 15);
        // act_step 2.5, 2 bits: S = 40, S_b = 160; thr 3: out = ceil(16 (p - 3) / 160)
        let a = Activation::new(2, 2.5, 3.0).unwrap();
        assert_eq!(a.step_b, 160);
        assert_eq!(a.apply(3), 0);
        assert_eq!(a.apply(4), 1); // 16 / 160 -> ceil 1
        assert_eq!(a.apply(13), 1); // 160 / 160 = 1 exactly
        assert_eq!(a.apply(14), 2);
        assert_eq!(a.apply(1000), 3);
        // Fractional threshold: 16 * (5 - 0.5) / 16 = 4.5 -> 5.
        let a = Activation::new(4, 1.0, 0.5).unwrap();
        assert_eq!(a.apply(5), 5);
        // act_step 0.03 floors to S = 0: rejected.
        assert!(Activation::new(4, 0.03, 0.0).is_err());
        // 1 bit: S_b = S * 8.
        assert_eq!(Activation::new(1, 1.0, 0.0).unwrap().step_b, 128);
    }

    /// The bounds `lo` / `hi` give the formula's own outputs: at, next to and between
    /// them, for integer and fractional thresholds, every width and steps from the smallest
    /// up, and at the ends of `DOMAIN` and beyond it.
    #[test]
    fn bounded_clip_equals_the_formula() {
        let thresholds = [0.0, 3.0, -7.0, 0.5, 0.3, -2.7, 1e-9, 12345.678, 1e12, -1e12];
        for bits in 1..=4 {
            for step in [0.0625, 0.1, 1.0, 2.5, 3.3, 100.0, 7e5] {
                for thr in thresholds {
                    let a = Activation::new(bits, step, thr).unwrap();
                    let mut ps: Vec<i64> = (-300..300).collect();
                    for b in [a.lo, a.hi, *DOMAIN.start(), *DOMAIN.end(), 0] {
                        ps.extend((-3..=3).map(|d| b.saturating_add(d)));
                    }
                    ps.extend([i64::MIN / 32, i64::MAX / 32, (thr * 1.7) as i64]);
                    ps.extend((0..200).map(|i| (a.lo + a.hi) / 2 + i * 37 - 3700));
                    for p in ps {
                        let want = a.formula(p);
                        let at = format!("bits {bits} step {step} thr {thr} p {p}");
                        assert_eq!(a.apply(p), want, "{at}");
                        if a.below(p) {
                            assert_eq!(want, 0, "{at}");
                        } else {
                            assert_eq!(a.apply_above(p), want, "{at}");
                        }
                    }
                    assert!(a.lo <= a.hi, "bits {bits} step {step} thr {thr}");
                }
            }
        }
    }

    #[test]
    fn fortran_order() {
        // (C, Y, X) = (2, 3, 4): (c=1, y=2, x=3) -> 3 + 4 * (2 + 3 * 1) = 23.
        assert_eq!(fortran_index(1, 2, 3, 3, 4), 23);
        assert_eq!(fortran_index(0, 1, 0, 3, 4), 4);
    }
}

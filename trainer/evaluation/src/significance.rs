//! Permutation tests of a difference in means: whether one set of controllers is better or
//! worse than another by more than the spread between its members (training seeds) or between
//! episodes explains. Exact where the permutations can be enumerated, else a seeded random
//! sample of them; no distribution is assumed.

use rand::{RngExt, SeedableRng};

/// Enumerate every permutation up to this many; sample beyond.
pub const EXACT_LIMIT: u64 = 200_000;

/// One-sided p-values of an observed difference `a − b` in means.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Test {
    /// The observed difference of the means, `mean(a) − mean(b)`.
    pub difference: f64,
    /// Probability, with no difference, of one at least this large.
    pub p_greater: f64,
    /// Probability, with no difference, of one at most this large.
    pub p_less: f64,
    /// Whether every permutation was counted (else a random sample of them).
    pub exact: bool,
    /// The smallest p-value these sample sizes allow (one permutation of all of them, or one
    /// more than the random ones): a level at or under it can never be reached.
    pub smallest_p: f64,
}

/// Binomial coefficient, saturating.
fn choose(n: u64, k: u64) -> u64 {
    let k = k.min(n - k);
    let mut c: u64 = 1;
    for i in 0..k {
        c = c.saturating_mul(n - i) / (i + 1);
        if c > EXACT_LIMIT * 1000 {
            return u64::MAX;
        }
    }
    c
}

/// Ties within rounding count as ties: the tolerance for differences of these values.
fn tolerance(values: impl Iterator<Item = f64>) -> f64 {
    1e-12 * values.map(f64::abs).fold(1e-300, f64::max)
}

/// Counts `stat ≥ observed − tol` and `stat ≤ observed + tol` over `stats` into p-values.
struct Tally {
    observed: f64,
    tol: f64,
    greater: u64,
    less: u64,
    total: u64,
}

impl Tally {
    fn new(observed: f64, tol: f64) -> Self {
        Self {
            observed,
            tol,
            greater: 0,
            less: 0,
            total: 0,
        }
    }

    fn add(&mut self, stat: f64) {
        self.total += 1;
        if stat >= self.observed - self.tol {
            self.greater += 1;
        }
        if stat <= self.observed + self.tol {
            self.less += 1;
        }
    }

    /// Exact counts are the p-values; a random sample counts the observed arrangement once
    /// more, so no p-value is 0.
    fn test(self, exact: bool) -> Test {
        let (g, l, t) = if exact {
            (self.greater, self.less, self.total)
        } else {
            (self.greater + 1, self.less + 1, self.total + 1)
        };
        Test {
            difference: self.observed,
            p_greater: g as f64 / t as f64,
            p_less: l as f64 / t as f64,
            exact,
            smallest_p: 1.0 / t as f64,
        }
    }
}

/// Two independent samples (e.g. each controller's mean, one per training seed): the
/// difference of their means against every way of dealing the pooled values into groups of
/// their sizes (or `rounds` random ones, seeded by `seed`). None with an empty sample or a
/// difference too large to represent.
pub fn two_sample(a: &[f64], b: &[f64], rounds: u32, seed: u64) -> Option<Test> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let pooled: Vec<f64> = a.iter().chain(b).copied().collect();
    let (n, k) = (pooled.len(), a.len());
    let total: f64 = pooled.iter().sum();
    let diff = |sum_a: f64| sum_a / k as f64 - (total - sum_a) / (n - k) as f64;
    let observed = diff(a.iter().sum());
    if !observed.is_finite() {
        return None;
    }
    let mut tally = Tally::new(observed, tolerance(pooled.iter().copied()));
    let exact = choose(n as u64, k as u64) <= EXACT_LIMIT;
    if exact {
        // Every k-subset of the pooled indices, in lexicographic order.
        let mut idx: Vec<usize> = (0..k).collect();
        loop {
            tally.add(diff(idx.iter().map(|&i| pooled[i]).sum()));
            let Some(j) = (0..k).rev().find(|&j| idx[j] < n - k + j) else {
                break;
            };
            idx[j] += 1;
            for m in j + 1..k {
                idx[m] = idx[m - 1] + 1;
            }
        }
    } else {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let mut order: Vec<usize> = (0..n).collect();
        for _ in 0..rounds {
            // A partial Fisher–Yates shuffle deals the first k.
            for i in 0..k {
                let j = rng.random_range(i..n);
                order.swap(i, j);
            }
            tally.add(diff(order[..k].iter().map(|&i| pooled[i]).sum()));
        }
    }
    Some(tally.test(exact))
}

/// Paired differences (the same episode under two controllers): their mean against every
/// assignment of signs (or `rounds` random ones, seeded by `seed`). None without a pair or with
/// a mean too large to represent.
pub fn paired(differences: &[f64], rounds: u32, seed: u64) -> Option<Test> {
    let n = differences.len();
    if n == 0 {
        return None;
    }
    let mean = |sum: f64| sum / n as f64;
    let observed = mean(differences.iter().sum());
    if !observed.is_finite() {
        return None;
    }
    let mut tally = Tally::new(observed, tolerance(differences.iter().copied()));
    let exact = n < 64 && (1u64 << n) <= EXACT_LIMIT;
    if exact {
        for signs in 0..(1u64 << n) {
            let sum = differences
                .iter()
                .enumerate()
                .map(|(i, d)| if signs >> i & 1 == 1 { -d } else { *d })
                .sum();
            tally.add(mean(sum));
        }
    } else {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        for _ in 0..rounds {
            let sum = differences
                .iter()
                .map(|d| if rng.random::<bool>() { -d } else { *d })
                .sum();
            tally.add(mean(sum));
        }
    }
    Some(tally.test(exact))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn separated_samples_are_told_apart_and_overlapping_ones_are_not() {
        // Five against five, wholly separated: only 1 of the C(10,5) = 252 deals is as extreme.
        let lo = [1.0, 1.1, 1.2, 1.3, 1.4];
        let hi = [2.0, 2.1, 2.2, 2.3, 2.4];
        let t = two_sample(&hi, &lo, 1000, 0).unwrap();
        assert!(t.exact);
        assert!((t.difference - 1.0).abs() < 1e-12);
        assert!((t.p_greater - 1.0 / 252.0).abs() < 1e-12, "{t:?}");
        assert!((t.p_less - 1.0).abs() < 1e-12);
        // The same values in both: no evidence either way.
        let t = two_sample(&lo, &lo, 1000, 0).unwrap();
        assert!(t.p_greater > 0.4 && t.p_less > 0.4, "{t:?}");
        // Interleaved samples.
        let t = two_sample(&[1.0, 1.2, 1.4], &[1.1, 1.3, 1.5], 1000, 0).unwrap();
        assert!(t.p_greater > 0.2 && t.p_less > 0.2, "{t:?}");
        assert_eq!(two_sample(&[], &lo, 10, 0), None);
        // Three against three can never reach 5 %: the smallest p is 1/20.
        let t = two_sample(&[1.0, 1.1, 1.2], &[2.0, 2.1, 2.2], 1000, 0).unwrap();
        assert!((t.p_less - 0.05).abs() < 1e-12 && (t.smallest_p - 0.05).abs() < 1e-12);
        // Sums past f64's range are not tested rather than tested wrong.
        assert_eq!(two_sample(&[1e308, 1e308], &[1e308, 1e308], 100, 0), None);
    }

    #[test]
    fn sampled_deals_agree_with_the_exact_count() {
        // 30 + 30 values: C(60, 30) deals, so sampled; a shift of 1 in a spread of ~0.3 is
        // as extreme as nothing else.
        let a: Vec<f64> = (0..30).map(|i| 1.0 + 0.01 * i as f64).collect();
        let b: Vec<f64> = (0..30).map(|i| 0.0 + 0.01 * i as f64).collect();
        let t = two_sample(&a, &b, 2000, 3).unwrap();
        assert!(!t.exact);
        assert!((t.p_greater - 1.0 / 2001.0).abs() < 1e-12, "{t:?}");
        // Seeded: the same p-values twice.
        assert_eq!(
            two_sample(&a[..20], &a[10..], 500, 9),
            two_sample(&a[..20], &a[10..], 500, 9)
        );
    }

    #[test]
    fn paired_differences_of_one_sign_are_significant_and_symmetric_ones_are_not() {
        // Ten episodes, each 0.1 worse: only the all-plus assignment of 1024 is as large.
        let d = [0.1; 10];
        let t = paired(&d, 1000, 0).unwrap();
        assert!(t.exact);
        assert!((t.p_greater - 1.0 / 1024.0).abs() < 1e-12, "{t:?}");
        let t = paired(&[0.1, -0.1, 0.2, -0.2], 1000, 0).unwrap();
        assert!(t.p_greater > 0.4 && t.p_less > 0.4, "{t:?}");
        // Fifty episodes: sampled.
        let t = paired(&[0.05; 50], 4000, 1).unwrap();
        assert!(!t.exact && t.p_greater < 1e-3 && t.p_less > 0.999, "{t:?}");
        assert_eq!(paired(&[], 10, 0), None);
        assert_eq!(paired(&[1e308, 1e308], 10, 0), None);
    }
}

//! Summary statistics of measured samples (timings, latencies).

/// The `p`-th percentile (0 < `p` <= 100) of `values` by the nearest-rank method: the smallest
/// value with at least `p` % of the sample at or below it. NaN for an empty sample.
pub fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    percentile_sorted(&v, p)
}

/// [`percentile`] of a sample sorted ascending.
pub fn percentile_sorted(sorted: &[f64], p: f64) -> f64 {
    quantile_sorted(sorted, p / 100.0)
}

/// The `q`-quantile (0 < `q` <= 1) by the nearest-rank method ([`percentile`] of `100 q`).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    quantile_sorted(&v, q)
}

/// [`quantile`] of a sample sorted ascending.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles_match_the_textbook_examples() {
        // The nearest-rank examples of the usual definition: 15, 20, 35, 40, 50.
        let v = [40.0, 15.0, 35.0, 20.0, 50.0];
        assert_eq!([5.0, 30.0, 40.0, 50.0, 100.0].map(|p| percentile(&v, p)), [15.0, 20.0, 20.0, 35.0, 50.0]);
        assert_eq!(percentile(&[3.0], 99.0), 3.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}

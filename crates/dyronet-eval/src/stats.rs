//! Descriptive statistics of the analyses: mean and standard deviation, ranks with average ties,
//! Pearson's and Spearman's correlation coefficients (as `scipy.stats.pearsonr` / `spearmanr`
//! compute them; `None` where scipy answers NaN).

/// Mean and population standard deviation (ddof 0); `None` for no values.
pub fn mean_std(v: &[f64]) -> Option<(f64, f64)> {
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n;
    Some((m, var.sqrt()))
}

/// Pearson's correlation coefficient. `None` when it is undefined: fewer than two pairs, a
/// non-finite value, lengths that differ, or a constant input (zero variance).
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 2 || x.iter().chain(y).any(|v| !v.is_finite()) {
        return None;
    }
    let n = x.len() as f64;
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    if sxx == 0.0 || syy == 0.0 {
        return None;
    }
    Some((sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
}

/// 1-based ranks; tied values share the average of the ranks they span (scipy's "average").
/// Values are ordered by [`f64::total_cmp`].
pub fn average_ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut ranks = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = r;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's rank correlation: Pearson's coefficient of the average ranks (ties share the mean
/// rank), as `scipy.stats.spearmanr`. `None` where scipy gives NaN: a constant input (every value
/// tied), fewer than two pairs, or a non-finite value; also when the lengths differ.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.iter().chain(y).any(|v| !v.is_finite()) {
        return None;
    }
    pearson(&average_ranks(x), &average_ranks(y))
}

/// `v` cut (not rounded) to `decimals` decimals, towards zero: how the paper prints its
/// coefficients (0.03566 is printed 0.035).
pub fn truncate(v: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (v * s).trunc() / s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn mean_and_population_std() {
        // 2, 4, 4, 4, 5, 5, 7, 9: mean 5, squared deviations sum to 32, 32 / 8 = 4.
        let (m, sd) = mean_std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).expect("test step");
        assert!(close(m, 5.0) && close(sd, 2.0), "{m} {sd}");
        assert_eq!(mean_std(&[]), None);
    }

    #[test]
    fn ranks_average_their_ties() {
        assert_eq!(average_ranks(&[]), Vec::<f64>::new());
        assert_eq!(average_ranks(&[3.0, 1.0, 2.0]), vec![3.0, 1.0, 2.0]);
        // Two tied at the bottom share (1 + 2) / 2; three tied at the top share (3 + 4 + 5) / 3.
        assert_eq!(
            average_ranks(&[7.0, 1.0, 7.0, 1.0, 7.0]),
            vec![4.0, 1.5, 4.0, 1.5, 4.0]
        );
        assert_eq!(average_ranks(&[2.0, 2.0, 2.0]), vec![2.0, 2.0, 2.0]);
        assert_eq!(average_ranks(&[-0.5, 10.0, -3.0]), vec![2.0, 3.0, 1.0]);
    }

    #[test]
    fn pearson_of_hand_computed_cases() {
        // x deviations [-1, 0, 1], y = 2x + 1: exactly 1; reversed: -1.
        assert!(close(
            pearson(&[1.0, 2.0, 3.0], &[3.0, 5.0, 7.0]).expect("test step"),
            1.0
        ));
        assert!(close(
            pearson(&[1.0, 2.0, 3.0], &[7.0, 5.0, 3.0]).expect("test step"),
            -1.0
        ));
        // x [1, 2, 3, 4] (deviations -1.5, -.5, .5, 1.5; sxx 5), y [2, 1, 4, 3] (deviations
        // -.5, -1.5, 1.5, .5; syy 5); sxy = .75 + .75 + .75 + .75 = 3: r = 3 / 5.
        assert!(close(
            pearson(&[1.0, 2.0, 3.0, 4.0], &[2.0, 1.0, 4.0, 3.0]).expect("test step"),
            0.6
        ));
        assert_eq!(pearson(&[1.0, 2.0], &[3.0, 3.0]), None);
        assert_eq!(pearson(&[1.0], &[3.0]), None);
        assert_eq!(pearson(&[1.0, f64::INFINITY], &[1.0, 2.0]), None);
    }

    #[test]
    fn spearman_of_a_hand_computed_case_with_ties() {
        // y ranks: [1, 2, 3.5, 5, 3.5]; deviations from 3: x [-2,-1,0,1,2], y [-2,-1,.5,2,.5];
        // sum of products 8, sums of squares 10 and 9.5: rho = 8 / sqrt(95).
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [5.0, 6.0, 7.0, 8.0, 7.0];
        assert_eq!(average_ranks(&y), vec![1.0, 2.0, 3.5, 5.0, 3.5]);
        let r = spearman(&x, &y).expect("test step");
        assert!(close(r, 8.0 / 95f64.sqrt()), "{r}");
        // Without ties: 1 - 6 sum(d^2) / (n (n^2 - 1)) = 1 - 12 / 60.
        let r = spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]).expect("test step");
        assert!(close(r, 0.8), "{r}");
        // Monotone but non-linear: exactly 1 (Pearson is not).
        let x = [1.0, 2.0, 3.0, 10.0];
        let y = [1.0, 4.0, 9.0, 1000.0];
        assert!(close(spearman(&x, &y).expect("test step"), 1.0));
        assert!(pearson(&x, &y).expect("test step") < 0.99);
        let neg: Vec<f64> = y.iter().map(|v| -v).collect();
        assert!(close(spearman(&x, &neg).expect("test step"), -1.0));
    }

    #[test]
    fn spearman_is_undefined_for_constant_or_short_input() {
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[4.0, 4.0, 4.0]), None);
        assert_eq!(spearman(&[2.0, 2.0], &[1.0, 3.0]), None);
        assert_eq!(spearman(&[1.0], &[1.0]), None);
        assert_eq!(spearman(&[], &[]), None);
        assert_eq!(spearman(&[1.0, 2.0], &[1.0, 2.0, 3.0]), None);
        assert_eq!(spearman(&[1.0, f64::NAN, 3.0], &[1.0, 2.0, 3.0]), None);
    }

    #[test]
    fn truncation_cuts_towards_zero() {
        assert!(close(truncate(0.035_659, 3), 0.035));
        assert!(close(truncate(-0.020_004, 3), -0.020));
        assert!(close(truncate(0.052_17, 3), 0.052));
    }

    #[test]
    fn spearman_of_the_papers_object_quantity_table() {
        // SPEC appendix A "Object quantity": mean objects per frame and the StreamYOLO / LSN / DAMO
        // sAP of all 24 val clips, in the table's order. The paper prints 0.052, 0.035 and -0.020.
        let obj = [
            35.30, 30.89, 25.16, 23.75, 23.37, 23.31, 23.08, 21.58, 21.38, 19.33, 18.19, 17.46,
            16.82, 16.30, 14.18, 14.08, 12.06, 11.89, 10.06, 10.04, 10.00, 8.95, 7.88, 6.92,
        ];
        let syolo = [
            20.9, 32.5, 30.2, 40.0, 25.6, 36.4, 38.6, 45.6, 26.3, 50.8, 24.8, 35.7, 39.6, 24.1,
            27.1, 60.0, 56.2, 18.0, 16.2, 48.3, 49.3, 23.3, 22.5, 31.9,
        ];
        let lsn = [
            20.9, 33.6, 29.2, 36.6, 25.2, 36.9, 40.0, 44.0, 25.2, 48.5, 27.2, 33.2, 39.2, 23.3,
            26.5, 61.7, 55.3, 18.5, 17.6, 46.0, 51.7, 23.4, 22.6, 32.8,
        ];
        let damo = [
            21.3, 35.2, 34.2, 40.2, 26.9, 40.9, 39.1, 45.1, 27.7, 53.1, 26.4, 38.8, 42.6, 25.1,
            26.9, 59.6, 54.9, 21.8, 17.9, 47.1, 58.9, 23.4, 24.5, 40.0,
        ];
        // StreamYOLO: no ties in either column, so rho = 1 - 6 sum(d^2) / (n (n^2 - 1)); the
        // squared rank differences sum to 2180 and n (n^2 - 1) = 24 * 575 = 13800:
        // rho = 1 - 13080 / 13800 = 720 / 13800 = 0.05217...
        let r = spearman(&obj, &syolo).expect("test step");
        assert!(close(r, 720.0 / 13800.0), "{r}");
        assert!(close(truncate(r, 3), 0.052), "{r}");
        // LSN has one tie (25.2 twice): 0.035659..., printed 0.035 (cut, not rounded: 0.036).
        let r = spearman(&obj, &lsn).expect("test step");
        assert!((r - 0.035_659_926_913_877_33).abs() < 1e-12, "{r}");
        assert!(close(truncate(r, 3), 0.035), "{r}");
        // DAMO (ties at 26.9 and 40.0): -0.020004..., printed -0.020.
        let r = spearman(&obj, &damo).expect("test step");
        assert!((r - (-0.020_004_349_244_370_21)).abs() < 1e-12, "{r}");
        assert!(close(truncate(r, 3), -0.020), "{r}");
    }
}

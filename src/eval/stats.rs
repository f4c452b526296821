//! Summary statistics of a list of errors, defined as evo defines them.

use crate::error::{Error, Result};

/// RMSE, mean, median, min, max and standard deviation of a non-empty list of errors.
///
/// As evo (numpy): the median of an even count is the mean of the two middle values and the
/// standard deviation is the population one (divided by n).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    /// Number of errors summarised.
    pub count: usize,
    /// Root mean square.
    pub rmse: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// Smallest error.
    pub min: f64,
    /// Largest error.
    pub max: f64,
    /// Population standard deviation.
    pub std: f64,
}

impl ErrorStats {
    /// Summarises `errors`; `what` names them in the error returned for an empty or non-finite
    /// list.
    pub fn from_errors(errors: &[f64], what: &str) -> Result<Self> {
        if errors.is_empty() {
            return Err(Error::degenerate(what, "no errors to summarise"));
        }
        if let Some(i) = errors.iter().position(|e| !e.is_finite()) {
            return Err(Error::degenerate(
                what,
                format!("error {i} is not finite ({})", errors[i]),
            ));
        }
        let n = errors.len() as f64;
        let mean = errors.iter().sum::<f64>() / n;
        let mean_sq = errors.iter().map(|e| e * e).sum::<f64>() / n;
        let var = errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len() % 2 == 1 {
            sorted[mid]
        } else {
            0.5 * (sorted[mid - 1] + sorted[mid])
        };
        Ok(Self {
            count: errors.len(),
            rmse: mean_sq.sqrt(),
            mean,
            median,
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            std: var.sqrt(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_hand_computed_values() {
        let s = ErrorStats::from_errors(&[3.0, 1.0, 4.0, 2.0], "t").unwrap();
        assert_eq!(s.count, 4);
        assert!((s.rmse - (30.0f64 / 4.0).sqrt()).abs() < 1e-15);
        assert_eq!(s.mean, 2.5);
        assert_eq!(s.median, 2.5);
        assert_eq!((s.min, s.max), (1.0, 4.0));
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        let odd = ErrorStats::from_errors(&[5.0, 1.0, 2.0], "t").unwrap();
        assert_eq!(odd.median, 2.0);
        assert!(ErrorStats::from_errors(&[], "t").is_err());
        assert!(ErrorStats::from_errors(&[1.0, f64::NAN], "t").is_err());
    }
}

//! `meta/stats.json`: per feature, the minimum, maximum, mean, standard deviation, count and
//! the 1st, 10th, 50th, 90th and 99th percentiles over every frame, in LeRobot's layout.
//!
//! The figures are exact: numbers are kept and sorted per element (percentiles interpolated
//! linearly between order statistics, as numpy's default), and images are counted in a
//! 256-bin histogram per channel, which holds every 8-bit value. (LeRobot's own writer
//! averages per-episode quantiles of sampled frames.) Image figures are of values scaled to
//! [0, 1], shaped `[3][1][1]`, as LeRobot writes them.

use serde_json::{json, Map, Value};

/// The percentiles LeRobot 0.4 writes, with their keys.
const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// Every value of each element of a numeric feature.
#[derive(Debug, Clone, Default)]
pub(crate) struct NumberStats {
    elements: Vec<Vec<f64>>,
    integer: bool,
}

impl NumberStats {
    /// Statistics of a feature of `len` elements; `integer` writes min and max as integers.
    pub(crate) fn new(len: usize, integer: bool) -> NumberStats {
        NumberStats {
            elements: vec![Vec::new(); len],
            integer,
        }
    }

    /// Adds one frame's values (as many as the feature has elements).
    pub(crate) fn push(&mut self, values: impl IntoIterator<Item = f64>) {
        for (element, v) in self.elements.iter_mut().zip(values) {
            element.push(v);
        }
    }

    /// The feature's entry of `stats.json`.
    pub(crate) fn to_json(&self) -> Value {
        let mut sorted = self.elements.clone();
        for e in &mut sorted {
            e.sort_by(f64::total_cmp);
        }
        let count = sorted.first().map_or(0, Vec::len);
        let per = |f: &dyn Fn(&[f64]) -> f64| -> Vec<f64> { sorted.iter().map(|e| f(e)).collect() };
        let ends = |pick: fn(&[f64]) -> Option<&f64>| -> Value {
            let values: Vec<f64> = sorted
                .iter()
                .map(|e| pick(e).copied().unwrap_or(0.0))
                .collect();
            if self.integer {
                json!(values.iter().map(|&v| v as i64).collect::<Vec<_>>())
            } else {
                json!(values)
            }
        };
        let mut out = Map::new();
        out.insert("min".into(), ends(<[f64]>::first));
        out.insert("max".into(), ends(<[f64]>::last));
        out.insert("mean".into(), json!(per(&|e| moments(e).0)));
        out.insert("std".into(), json!(per(&|e| moments(e).1)));
        out.insert("count".into(), json!([count]));
        for (key, q) in QUANTILES {
            out.insert(key.into(), json!(per(&|e| quantile(e, q))));
        }
        Value::Object(out)
    }
}

/// The mean and the population standard deviation.
fn moments(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// The `q` quantile of sorted values, interpolated linearly between order statistics.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let at = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (at - lo as f64)
}

/// Every 8-bit value of an RGB feature, counted per channel.
#[derive(Debug, Clone)]
pub(crate) struct ImageStats {
    counts: [[u64; 256]; 3],
    frames: u64,
}

impl Default for ImageStats {
    fn default() -> Self {
        ImageStats {
            counts: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl ImageStats {
    /// Adds one frame's interleaved RGB bytes.
    pub(crate) fn push(&mut self, rgb: &[u8]) {
        for pixel in rgb.chunks_exact(3) {
            for (c, &v) in pixel.iter().enumerate() {
                self.counts[c][usize::from(v)] += 1;
            }
        }
        self.frames += 1;
    }

    /// The feature's entry of `stats.json`.
    pub(crate) fn to_json(&self) -> Value {
        let channel = |f: &dyn Fn(&[u64; 256]) -> f64| -> Value {
            json!(self
                .counts
                .iter()
                .map(|h| [[f(h) / 255.0]])
                .collect::<Vec<_>>())
        };
        let mut out = Map::new();
        out.insert(
            "min".into(),
            channel(&|h| h.iter().position(|&c| c > 0).unwrap_or(0) as f64),
        );
        out.insert(
            "max".into(),
            channel(&|h| h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64),
        );
        out.insert("mean".into(), channel(&|h| histogram_moments(h).0));
        out.insert("std".into(), channel(&|h| histogram_moments(h).1));
        out.insert("count".into(), json!([self.frames]));
        for (key, q) in QUANTILES {
            out.insert(key.into(), channel(&|h| histogram_quantile(h, q)));
        }
        Value::Object(out)
    }
}

fn histogram_moments(h: &[u64; 256]) -> (f64, f64) {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return (0.0, 0.0);
    }
    let n = n as f64;
    let mean = h
        .iter()
        .enumerate()
        .map(|(v, &c)| v as f64 * c as f64)
        .sum::<f64>()
        / n;
    let var = h
        .iter()
        .enumerate()
        .map(|(v, &c)| c as f64 * (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    (mean, var.sqrt())
}

/// The k-th smallest value (from 0) of the values a histogram counts.
fn order_statistic(h: &[u64; 256], k: u64) -> f64 {
    let mut seen = 0;
    for (v, &c) in h.iter().enumerate() {
        seen += c;
        if seen > k {
            return v as f64;
        }
    }
    255.0
}

fn histogram_quantile(h: &[u64; 256], q: f64) -> f64 {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let at = q * (n - 1) as f64;
    let (lo, hi) = (at.floor() as u64, at.ceil() as u64);
    let (a, b) = (order_statistic(h, lo), order_statistic(h, hi));
    a + (b - a) * (at - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn number_statistics_are_numpys() {
        let mut s = NumberStats::new(2, false);
        for i in 0..5 {
            s.push([f64::from(i), -f64::from(i)]);
        }
        let v = s.to_json();
        assert_eq!(v["min"], json!([0.0, -4.0]));
        assert_eq!(v["max"], json!([4.0, 0.0]));
        assert_eq!(v["mean"], json!([2.0, -2.0]));
        assert_eq!(v["std"][0].as_f64().unwrap(), 2f64.sqrt());
        assert_eq!(v["count"], json!([5]));
        // numpy.quantile([0, 1, 2, 3, 4], 0.1) = 0.4
        assert!((v["q10"][0].as_f64().unwrap() - 0.4).abs() < 1e-12);
        assert_eq!(v["q50"], json!([2.0, -2.0]));
    }

    #[test]
    fn image_statistics_match_the_pixels_values() {
        let mut s = ImageStats::default();
        // Two frames of one pixel: (0, 255, 51) and (255, 255, 102).
        s.push(&[0, 255, 51]);
        s.push(&[255, 255, 102]);
        let v = s.to_json();
        assert_eq!(v["count"], json!([2]));
        assert_eq!(v["min"][0][0][0], json!(0.0));
        assert_eq!(v["max"][0][0][0], json!(1.0));
        assert_eq!(v["mean"][0][0][0], json!(0.5));
        assert_eq!(v["std"][1][0][0], json!(0.0));
        assert!((v["mean"][2][0][0].as_f64().unwrap() - 0.3).abs() < 1e-12);
        // The median of 51 and 102, interpolated: 76.5 / 255.
        assert!((v["q50"][2][0][0].as_f64().unwrap() - 0.3).abs() < 1e-12);
    }
}

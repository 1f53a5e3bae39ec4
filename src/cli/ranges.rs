//! Value parsers that give every numeric option a range: a value outside it
//! is a usage error (exit 2) naming the option, before any work.

/// A finite f64 within `lo..=hi` (`lo_open`: excluding `lo`).
fn f64_within(s: &str, lo: f64, lo_open: bool, hi: f64, what: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a number"))?;
    let above_lo = if lo_open { v > lo } else { v >= lo };
    if v.is_finite() && above_lo && v <= hi {
        Ok(v)
    } else {
        let from = if lo_open { "above" } else { "from" };
        Err(format!("{what} must be {from} {lo} to {hi}, not {s}"))
    }
}

/// A sample rate: above 0, at most 10 MHz.
pub fn rate_hz(s: &str) -> Result<f64, String> {
    f64_within(s, 0.0, true, 1e7, "a sample rate in Hz")
}

/// A detector threshold in noise scales (see `DetectorParams::validate`).
pub fn threshold_k(s: &str) -> Result<f64, String> {
    f64_within(
        s,
        rlcnn::pipeline::segment::DetectorParams::default().backtrack_k,
        false,
        1e4,
        "the threshold in noise scales (below the backtracking level 3, noise alone starts collisions)",
    )
}

/// A gap tolerance in sample periods.
pub fn gap_periods(s: &str) -> Result<f64, String> {
    f64_within(s, 1.0, true, 1e6, "the gap tolerance in sample periods")
}

/// A sensor full scale, in recorded units.
pub fn full_scale(s: &str) -> Result<f32, String> {
    f64_within(s, 0.0, true, f32::MAX as f64, "a full scale").map(|v| v as f32)
}

/// A GPU wait timeout, seconds.
pub fn timeout_s(s: &str) -> Result<f64, String> {
    f64_within(s, 0.0, true, 86_400.0, "a timeout in seconds")
}

/// A CPU thread count: 0 (every core) to the library's bound
/// ([`rlcnn::backend::cpu_threads`], the one check all front ends share).
pub fn threads(s: &str) -> Result<u32, String> {
    let n: u32 = s
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number of threads"))?;
    rlcnn::backend::cpu_threads(Some(n as usize)).map_err(|e| e.to_string())?;
    Ok(n)
}

/// A comparison tolerance.
pub fn tolerance(s: &str) -> Result<f32, String> {
    f64_within(s, 0.0, false, 1.0, "a tolerance").map(|v| v as f32)
}

/// A time budget, seconds.
pub fn budget_s(s: &str) -> Result<f64, String> {
    f64_within(s, 0.0, true, 3_600.0, "a time budget in seconds")
}

/// A learning rate.
pub fn learning_rate(s: &str) -> Result<f64, String> {
    f64_within(s, 0.0, true, 10.0, "a learning rate")
}

/// A weight decay: from 0 to 1.
pub fn weight_decay(s: &str) -> Result<f64, String> {
    f64_within(s, 0.0, false, 1.0, "a weight decay")
}

/// An initial LSTM forget-gate bias.
pub fn forget_bias(s: &str) -> Result<f32, String> {
    f64_within(s, -100.0, false, 100.0, "a forget-gate bias").map(|v| v as f32)
}

/// A list of batch sizes, each 1 to `max`.
pub fn batch_size_list(max: usize) -> impl Fn(&str) -> Result<usize, String> + Clone {
    move |s: &str| {
        let v: usize = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a whole number"))?;
        if (1..=max).contains(&v) {
            Ok(v)
        } else {
            Err(format!("a batch size must be from 1 to {max}, not {v}"))
        }
    }
}

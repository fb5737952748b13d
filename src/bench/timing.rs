//! The one way lightspeed times a runtime, for `bench`, `eval` and `study`: a warm-up call
//! first (it builds the runtime's plans: seconds on a loaded machine), then timed calls.

use std::time::Instant;

use anyhow::Result;

/// `f`'s result and the seconds it took.
pub fn timed<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let t = Instant::now();
    let v = f()?;
    Ok((v, t.elapsed().as_secs_f64()))
}

/// Seconds of one call of `f` after a warm-up call (so `f` runs twice): the cost a budget is
/// sized by.
pub fn probe(mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    Ok(timed(f)?.1)
}

/// Seconds of each timed call of `f`, sorted (fastest first), after a warm-up call: at least
/// `min_runs` calls, more until `target_s` seconds have passed since the warm-up began, and
/// none begun after `budget_s`.
pub fn repeat(
    min_runs: usize,
    target_s: f64,
    budget_s: f64,
    mut f: impl FnMut() -> Result<()>,
) -> Result<Vec<f64>> {
    let start = Instant::now();
    f()?;
    let mut times = vec![];
    while times.len() < min_runs.max(1) || start.elapsed().as_secs_f64() < target_s {
        times.push(timed(&mut f)?.1);
        if start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    times.sort_by(f64::total_cmp);
    Ok(times)
}

/// The `p`-th percentile (0–100, nearest rank) of sorted values; NaN when there are none.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = (p / 100.0 * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeat_warms_up_then_times_at_least_min_runs_sorted() {
        let mut calls = 0;
        let t = repeat(3, 0.0, 10.0, || {
            calls += 1;
            std::thread::sleep(std::time::Duration::from_micros(
                200 * (4 - calls as u64 % 4),
            ));
            Ok(())
        })
        .unwrap();
        assert_eq!(calls, 4, "one warm-up and three timed calls");
        assert_eq!(t.len(), 3);
        assert!(t.windows(2).all(|w| w[0] <= w[1]), "{t:?}");
        assert!(t[0] >= 1e-4, "{t:?}");
        let mut n = 0;
        let p = probe(|| {
            n += 1;
            Ok(())
        })
        .unwrap();
        assert!(n == 2 && p >= 0.0);
        assert!(repeat(1, 0.0, 1.0, || anyhow::bail!("no")).is_err());
        assert_eq!(percentile(&[1.0, 2.0, 3.0], 50.0), 2.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}

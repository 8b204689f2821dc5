//! The process's peak resident memory (Linux `/proc/self/status` VmHWM),
//! and resetting it so that one measurement's peak is its own.

/// Peak resident set size [bytes] since the start or the last [`reset_peak`];
/// 0 where the platform does not say.
pub fn peak_rss() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb * 1024.0)
        .unwrap_or(0.0)
}

/// Resets the peak to the current resident size (writing 5 to
/// `/proc/self/clear_refs`); false where the platform does not allow it.
pub fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_large_allocation_raises_the_peak_and_a_reset_lowers_it() {
        if peak_rss() == 0.0 || !reset_peak() {
            return; // not Linux
        }
        let before = peak_rss();
        let v = vec![1u8; 64 << 20];
        std::hint::black_box(&v);
        assert!(peak_rss() >= before + 60e6, "{before} -> {}", peak_rss());
        drop(v);
        assert!(reset_peak());
        assert!(peak_rss() < before + 60e6 + 8e6);
    }
}

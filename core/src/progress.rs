//! The progress bar every long step draws.

pub use indicatif::ProgressBar;
use indicatif::ProgressStyle;

/// `what [elapsed] bar pos/len unit message (eta)`, hidden when `show` is
/// false; `len` 0 leaves the length to be set later.
pub fn bar(show: bool, len: u64, what: &str, unit: &str) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {unit} {{msg}} (eta {{eta}})"
        ))
        .expect("valid template"),
    );
    bar
}

/// Prints `line` above `bar` while it is drawn, else on stderr: a bar is
/// not drawn when it was hidden or stderr is not a terminal (a log file),
/// and `ProgressBar::println` would drop the line there.
pub fn println(bar: &ProgressBar, line: &str) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

/// Prints `line` on stderr only when progress was asked for (`show`) and
/// `bar` cannot draw it, so a long step logged to a file still shows where
/// it stands; on a terminal the bar itself does.
pub fn log(bar: &ProgressBar, show: bool, line: &str) {
    if show && bar.is_hidden() {
        eprintln!("{line}");
    }
}

/// Moves `bar` to `done` of `total` and [`log`]s `line()` when `done`
/// crosses a tenth of `total`, for a step that reports every unit of
/// work: ten lines in a log file.
pub fn advance(bar: &ProgressBar, show: bool, done: u64, total: u64, line: impl FnOnce() -> String) {
    bar.set_length(total);
    bar.set_position(done);
    if show && bar.is_hidden() && crosses_tenth(done, total) {
        eprintln!("{}", line());
    }
}

/// Whether `done` is the first count at or past one of the tenths of `total`.
fn crosses_tenth(done: u64, total: u64) -> bool {
    done > 0 && total > 0 && done * 10 / total != (done - 1) * 10 / total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hidden_bar_is_what_lines_fall_back_from() {
        // A bar asked to show is drawn only on a terminal; elsewhere it is
        // hidden, and `println` / `log` write its lines to stderr.
        assert!(bar(false, 10, "x", "steps").is_hidden());
        let shown = bar(true, 10, "x", "steps");
        assert_eq!(shown.is_hidden(), !std::io::IsTerminal::is_terminal(&std::io::stderr()));
    }

    #[test]
    fn tenths_are_crossed_once_each_and_at_the_end() {
        for (total, n) in [(1u64, 1), (7, 7), (10, 10), (25, 10), (1000, 10)] {
            let crossed: Vec<u64> = (0..=total).filter(|&d| crosses_tenth(d, total)).collect();
            assert_eq!(crossed.len(), n, "{total}: {crossed:?}");
            assert_eq!(crossed.last(), Some(&total));
        }
        assert!(!crosses_tenth(0, 0) && !crosses_tenth(3, 0));
    }
}

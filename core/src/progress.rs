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

//! The progress bars of long work (feature extraction, map building, the demo's rendering), in
//! one style for every tool.

/// A progress bar for `len` items in the tools' common style, labelled `message`.
pub fn bar(len: u64, message: impl Into<String>) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(message.into());
    bar
}

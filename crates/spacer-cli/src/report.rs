//! How the binaries print an error that ends them: its message, then each cause that says
//! something the message before it has not said already.

use std::error::Error as StdError;
use std::fmt::Write as _;

/// The text printed for an error that ends a command: `Error: <message>`, then under
/// `Caused by:` each cause in order, except a cause whose message is already part of the message
/// before it.
///
/// The library's errors name their source in their own message (`cannot read a.json: <why>`),
/// and also hand the source on, so that a plain walk of the chain would print most causes
/// twice.
pub fn error_report(err: &(dyn StdError + 'static)) -> String {
    let mut out = format!("Error: {err}");
    let mut previous = err.to_string();
    let mut causes = Vec::new();
    let mut next = err.source();
    while let Some(cause) = next {
        let message = cause.to_string();
        if !previous.contains(&message) {
            causes.push(message.clone());
        }
        previous = message;
        next = cause.source();
    }
    if !causes.is_empty() {
        out.push_str("\n\nCaused by:");
        for (i, cause) in causes.iter().enumerate() {
            if causes.len() == 1 {
                let _ = write!(out, "\n    {cause}");
            } else {
                let _ = write!(out, "\n    {i}: {cause}");
            }
        }
    }
    out
}

/// The exit status of a binary whose work returned `result`: success, or failure after printing
/// [`error_report`] of the error to stderr (and the backtrace, where `RUST_BACKTRACE` had one
/// captured).
pub fn exit_status(result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("{}", error_report(err.as_ref()));
            if err.backtrace().status() == std::backtrace::BacktraceStatus::Captured {
                eprintln!("\nStack backtrace:\n{}", err.backtrace());
            }
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An error with a message and an optional source.
    #[derive(Debug)]
    struct Layer {
        message: String,
        source: Option<Box<Layer>>,
    }

    impl std::fmt::Display for Layer {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(&self.message)
        }
    }

    impl StdError for Layer {
        fn source(&self) -> Option<&(dyn StdError + 'static)> {
            self.source
                .as_deref()
                .map(|s| s as &(dyn StdError + 'static))
        }
    }

    fn chain(messages: &[&str]) -> Layer {
        let mut layer: Option<Box<Layer>> = None;
        for m in messages.iter().rev() {
            layer = Some(Box::new(Layer {
                message: (*m).to_string(),
                source: layer,
            }));
        }
        *layer.expect("at least one message")
    }

    #[test]
    fn a_cause_the_message_before_it_already_says_is_printed_once() {
        let err = chain(&[
            "loading p.json",
            "preference context: pair 0: the patches are the same",
            "pair 0: the patches are the same",
        ]);
        assert_eq!(
            error_report(&err),
            "Error: loading p.json\n\nCaused by:\n    preference context: pair 0: the patches are the same"
        );
    }

    #[test]
    fn a_message_that_names_its_source_gets_no_caused_by() {
        let err = chain(&[
            "cannot open a.png: No such file or directory (os error 2)",
            "No such file or directory (os error 2)",
        ]);
        assert_eq!(
            error_report(&err),
            "Error: cannot open a.png: No such file or directory (os error 2)"
        );
    }

    #[test]
    fn causes_that_add_something_are_all_kept_and_numbered() {
        let err = chain(&["running the demo", "loading the model", "file is truncated"]);
        assert_eq!(
            error_report(&err),
            "Error: running the demo\n\nCaused by:\n    0: loading the model\n    1: file is truncated"
        );
    }
}

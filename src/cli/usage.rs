//! Exit codes, and the error type of a refused command line.
//!
//! Every command checks its flags, their values and the paths they name before it opens
//! anything; a refusal there is a [`UsageError`] and exits with [`EXIT_USAGE`], like
//! clap's own refusals. A failure while working exits with [`EXIT_FAILURE`].

/// The work completed.
pub const EXIT_OK: u8 = 0;
/// The work failed (a file that cannot be read, a link that fails, a fit that does not
/// converge).
pub const EXIT_FAILURE: u8 = 1;
/// The command line was refused before anything was opened (as clap's own refusals).
pub const EXIT_USAGE: u8 = 2;
/// `run` completed but incomplete: data dropped, the link lost and resumed, or no Q_av.
pub const EXIT_INCOMPLETE: u8 = 3;
/// Interrupted: SIGINT (Ctrl-C), or Stop or Vent on the live page.
pub const EXIT_INTERRUPTED: u8 = 130;
/// Terminated: SIGTERM or SIGHUP.
pub const EXIT_TERMINATED: u8 = 143;

/// A refusal of the command line: a flag, its value, a combination of flags, an input that
/// does not exist or an output that would be replaced without `--overwrite`. Nothing has
/// been opened or written. Exit code [`EXIT_USAGE`].
#[derive(Debug)]
pub struct UsageError(anyhow::Error);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}

impl std::error::Error for UsageError {}

impl From<anyhow::Error> for UsageError {
    fn from(e: anyhow::Error) -> Self {
        UsageError(e)
    }
}

/// Marks the errors of a command's checking phase as refusals of the command line, except
/// those that come from the operating system (a config file that cannot be read is a
/// failure, exit code 1, not a usage error).
pub fn usage<T>(r: anyhow::Result<T>) -> anyhow::Result<T> {
    r.map_err(|e| {
        if e.chain().any(|c| c.is::<std::io::Error>()) {
            e
        } else {
            anyhow::Error::new(UsageError(e))
        }
    })
}

/// The exit code of a command's error: [`EXIT_USAGE`] for a refused command line,
/// [`EXIT_FAILURE`] otherwise.
pub fn exit_code_of(e: &anyhow::Error) -> u8 {
    if e.chain().any(|c| c.is::<UsageError>()) {
        EXIT_USAGE
    } else {
        EXIT_FAILURE
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn refusals_exit_2_and_os_failures_exit_1() {
        let refused: anyhow::Result<()> = Err(anyhow::anyhow!("--freq-hz = 500 is out of range"));
        let e = usage(refused).unwrap_err();
        assert_eq!(exit_code_of(&e), EXIT_USAGE);
        assert_eq!(e.to_string(), "--freq-hz = 500 is out of range");
        // Context added later keeps the classification.
        let e = Err::<(), _>(e).context("planning the run").unwrap_err();
        assert_eq!(exit_code_of(&e), EXIT_USAGE);
        let io: anyhow::Result<()> =
            Err(std::io::Error::other("disk on fire")).context("reading x");
        assert_eq!(exit_code_of(&usage(io).unwrap_err()), EXIT_FAILURE);
        assert_eq!(
            exit_code_of(&anyhow::anyhow!("a link failed")),
            EXIT_FAILURE
        );
    }
}

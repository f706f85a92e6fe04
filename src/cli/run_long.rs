//! `run`'s flags for long runs: split recordings (`--split-every`, `--split-size`) and the
//! disk-space margin (`--disk-margin-mb`).

use clap::Args;
use pumpbench_record::split::SplitPolicy;
use pumpbench_runtime::run_request::RunRequest;
use std::time::Duration;

/// Split recordings.
#[derive(Debug, Clone, Args, Default)]
pub struct LongRunArgs {
    /// Start a new MCAP file at the first cycle start once the current one spans this much
    /// run time (`10min`, `1h`, `3600`; [10 s, 7 days]): parts STEM-0000.mcap, STEM-0001.mcap, …
    /// after --output STEM.mcap, each complete on its own.
    #[arg(long, value_name = "DURATION", value_parser = parse_split_every)]
    pub split_every: Option<Duration>,
    /// Start a new MCAP file at the first cycle start once the current one holds this many
    /// MB (10^6 bytes; [1, 1000000]).
    #[arg(long, value_name = "MB", value_parser = parse_split_size)]
    pub split_size: Option<f64>,
    /// Warn (before the run and on /log during it) when less than this much free space,
    /// MB, is or would be left where the recording goes ([0, 10000000]).
    #[arg(long, value_name = "MB", default_value_t = RunRequest::DEFAULT_DISK_MARGIN_BYTES as f64 / 1e6, value_parser = parse_margin)]
    pub disk_margin_mb: f64,
}

impl LongRunArgs {
    /// The free space to keep, bytes.
    pub fn disk_margin_bytes(&self) -> u64 {
        (self.disk_margin_mb * 1e6).round() as u64
    }

    /// The split policy the flags ask for.
    pub fn split_policy(&self) -> SplitPolicy {
        SplitPolicy {
            every_s: self.split_every.map(|d| d.as_secs_f64()),
            size_bytes: self.split_size.map(|mb| (mb * 1e6).round() as u64),
        }
    }
}

fn parse_split_every(s: &str) -> Result<Duration, String> {
    let d = crate::cli::run::parse_duration(s)?;
    if d < Duration::from_secs(10) {
        return Err(format!("`{s}`: allowed [10 s, 7 days]"));
    }
    Ok(d)
}

fn parse_split_size(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: expected MB, e.g. 500"))?;
    if !(1.0..=1e6).contains(&v) {
        return Err(format!("`{s}`: allowed [1, 1000000] MB"));
    }
    Ok(v)
}

fn parse_margin(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: expected MB, e.g. 1000"))?;
    if !(0.0..=1e7).contains(&v) {
        return Err(format!("`{s}`: allowed [0, 10000000] MB"));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_enforced() {
        assert!(parse_split_every("5").is_err());
        assert_eq!(
            parse_split_every("10min").unwrap(),
            Duration::from_secs(600)
        );
        assert!(parse_split_size("0.5").is_err());
        assert!(parse_split_size("NaN").is_err());
        assert_eq!(parse_split_size("250").unwrap(), 250.0);
    }

    #[test]
    fn durations_take_an_hour_suffix_and_keep_the_other_forms() {
        let d = crate::cli::run::parse_duration;
        assert_eq!(d("24h").unwrap(), Duration::from_secs(86_400));
        assert_eq!(d("1.5h").unwrap(), Duration::from_secs(5_400));
        assert_eq!(d(" 2 h ").unwrap(), Duration::from_secs(7_200));
        assert_eq!(d("30").unwrap(), Duration::from_secs(30));
        assert_eq!(d("30s").unwrap(), Duration::from_secs(30));
        assert_eq!(d("2min").unwrap(), Duration::from_secs(120));
        assert_eq!(d("500ms").unwrap(), Duration::from_millis(500));
        assert!(d("169h").is_err(), "beyond 7 days");
        assert!(d("0h").is_err() && d("h").is_err() && d("1hh").is_err());
        assert_eq!(parse_split_every("1h").unwrap(), Duration::from_secs(3600));
        assert!(parse_split_every("0.001h").is_err(), "below 10 s");
    }
}

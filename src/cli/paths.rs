//! Output paths that would destroy data are refused before anything is opened: an output
//! that is one of the inputs, or the same file as another output.

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

/// The file a path names, as far as it can be resolved (an output need not exist yet: its
/// folder is resolved and its name kept).
fn resolved(p: &Path) -> Option<PathBuf> {
    if p.as_os_str().is_empty() {
        return None;
    }
    if let Ok(c) = std::fs::canonicalize(p) {
        return Some(c);
    }
    let name = p.file_name()?;
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    Some(std::fs::canonicalize(parent).ok()?.join(name))
}

/// Refuses an output (flag, path) that resolves to an input or to another output, naming
/// both flags.
pub fn refuse_clashes(inputs: &[(&str, &Path)], outputs: &[(&str, Option<&Path>)]) -> Result<()> {
    let ins: Vec<(&str, PathBuf)> = inputs
        .iter()
        .filter_map(|(f, p)| Some((*f, resolved(p)?)))
        .collect();
    let outs: Vec<(&str, PathBuf, &Path)> = outputs
        .iter()
        .filter_map(|(f, p)| p.and_then(|p| Some((*f, resolved(p)?, p))))
        .collect();
    for (i, (flag, path, given)) in outs.iter().enumerate() {
        if let Some((in_flag, _)) = ins.iter().find(|(_, q)| q == path) {
            bail!(
                "{flag} {} is the same file as {in_flag}: writing it would destroy the input; give another path",
                given.display()
            );
        }
        if let Some((other, _, _)) = outs[..i].iter().find(|(_, q, _)| q == path) {
            bail!(
                "{flag} {} is the same file as {other}: give each output its own path",
                given.display()
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_on_an_input_or_another_output_is_refused() {
        let dir = std::env::temp_dir().join(format!("pumpbench-paths-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rec = dir.join("rec.mcap");
        std::fs::write(&rec, b"x").unwrap();
        let same = dir.join(".").join("rec.mcap");
        let e = refuse_clashes(&[("FILE", &rec)], &[("--output", Some(&same))]).unwrap_err();
        assert!(e.to_string().contains("--output") && e.to_string().contains("FILE"));
        let png = dir.join("x.png");
        let e =
            refuse_clashes(&[], &[("--output", Some(&png)), ("--plot", Some(&png))]).unwrap_err();
        assert!(e.to_string().contains("--plot") && e.to_string().contains("--output"));
        refuse_clashes(
            &[("FILE", &rec)],
            &[("--output", Some(&dir.join("new.mcap"))), ("--csv", None)],
        )
        .unwrap();
    }
}

//! `docs/results/<topic>.json` (SPEC §9): a flat object of named numbers plus `command` and
//! `date`, written only by the command that measured them.

use std::path::Path;

use anyhow::{Context, Result};
use serde_json::{Map, Value};

/// The command line of this process, as a user would retype it.
pub fn command_line() -> String {
    let mut args = std::env::args();
    let _exe = args.next();
    std::iter::once("mcp".to_owned())
        .chain(args)
        .collect::<Vec<_>>()
        .join(" ")
}

/// Today's date (UTC) as YYYY-MM-DD.
pub fn today() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    // Civil-from-days (H. Hinnant).
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// Writes `fields` + `command` + `date` to `path`.
pub fn write(path: &Path, mut fields: Map<String, Value>) -> Result<()> {
    fields.insert("command".into(), command_line().into());
    fields.insert("date".into(), today().into());
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(
        path,
        serde_json::to_string_pretty(&Value::Object(fields))? + "\n",
    )
    .with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    #[test]
    fn date_format() {
        let d = super::today();
        assert_eq!(d.len(), 10);
        assert!(d.starts_with("20"));
    }
}

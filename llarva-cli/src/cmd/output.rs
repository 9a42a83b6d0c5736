//! Writing to standard output without panicking when the reader goes away (`llarva ... | head`).

use std::io::{self, Write};
use std::path::PathBuf;

use anyhow::Context;

/// Runs `write` on a locked, buffered standard output. A closed pipe is not an error: the reader
/// has all it wanted.
pub fn print(write: impl FnOnce(&mut dyn Write) -> io::Result<()>) -> io::Result<()> {
    let stdout = io::stdout();
    let mut out = io::BufWriter::new(stdout.lock());
    match write(&mut out).and_then(|()| out.flush()) {
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Ok(()),
        other => other,
    }
}

/// What `--json [PATH]` asks of a command that prints a table: with a path, the JSON report
/// written there (atomically) and the table printed; with none, the JSON on stdout instead of
/// the table; without the flag, the table alone. `what` names the file in the message.
pub fn emit(
    report: &impl serde::Serialize,
    table: &str,
    json: Option<Option<PathBuf>>,
    what: &str,
) -> anyhow::Result<()> {
    match json {
        Some(Some(path)) => {
            let text = serde_json::to_string_pretty(report)?;
            llarva_model::write_atomic(&path, text.as_bytes())
                .with_context(|| format!("cannot write {}", path.display()))?;
            print(|out| out.write_all(table.as_bytes())).context("writing the table")?;
            eprintln!("{what} written to {}", path.display());
        }
        Some(None) => print(|out| {
            serde_json::to_writer_pretty(&mut *out, report)?;
            writeln!(out)
        })?,
        None => print(|out| out.write_all(table.as_bytes())).context("writing the table")?,
    }
    Ok(())
}

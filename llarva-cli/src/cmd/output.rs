//! Writing to standard output without panicking when the reader goes away (`llarva ... | head`).

use std::io::{self, Write};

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

//! Parquet files through the `parquet` crate's record API: the footer checked before the
//! decoder sees the file, row groups read only where they hold the rows asked for, columns
//! projected by name, and the decoder's panics (it has had some on corrupt input) turned into
//! errors naming the file.
//!
//! The record API gives each row as named [`Field`]s. It is slower per value than the arrow
//! reader, but LeRobot rows are a handful of small vectors and one PNG, and it builds without
//! the arrow crates.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::ops::Range;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{Field, Row};
use parquet::schema::types::Type;

use crate::error::{LeRobotError, Result};
use crate::Limits;

/// An open parquet file.
pub(crate) struct Table {
    path: PathBuf,
    episode: Option<usize>,
    reader: SerializedFileReader<File>,
}

/// `PAR1`, at both ends of a parquet file.
const MAGIC: &[u8; 4] = b"PAR1";

impl Table {
    /// Opens `path`, checking its size and footer against `limits` first; `episode` names the
    /// episode being read in errors.
    pub(crate) fn open(path: &Path, episode: Option<usize>, limits: &Limits) -> Result<Table> {
        let mut file = File::open(path).map_err(|e| LeRobotError::io(path, "cannot open", &e))?;
        let size = file
            .metadata()
            .map_err(|e| LeRobotError::io(path, "cannot read the size", &e))?
            .len();
        if size > limits.parquet_file_bytes {
            return Err(LeRobotError::TooLarge {
                path: path.to_path_buf(),
                episode,
                what: "the parquet file (bytes)".into(),
                size,
                limit: limits.parquet_file_bytes,
            });
        }
        let footer = |message: String| LeRobotError::Footer {
            path: path.to_path_buf(),
            episode,
            message,
        };
        if size < 12 {
            return Err(footer(format!(
                "{size} bytes: too short to be a parquet file (a torn copy, or the writer never closed it)"
            )));
        }
        let mut head = [0u8; 4];
        let mut tail = [0u8; 8];
        let read = (|| {
            file.read_exact(&mut head)?;
            file.seek(SeekFrom::End(-8))?;
            file.read_exact(&mut tail)
        })();
        read.map_err(|e| LeRobotError::io(path, "cannot read", &e))?;
        if &head != MAGIC {
            return Err(footer(
                "does not start with PAR1: not a parquet file".into(),
            ));
        }
        if &tail[4..] != MAGIC {
            return Err(footer(
                "does not end with the PAR1 footer: the file is torn, or its writer never finished it (LeRobot v3.0 writes the footers in finalize())".into(),
            ));
        }
        let metadata_len = u64::from(u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]));
        if metadata_len + 12 > size {
            return Err(footer(format!(
                "the footer says its metadata is {metadata_len} bytes, more than the file's {size}: the file is torn"
            )));
        }
        if metadata_len > limits.parquet_metadata_bytes {
            return Err(LeRobotError::TooLarge {
                path: path.to_path_buf(),
                episode,
                what: "the parquet footer's metadata (bytes)".into(),
                size: metadata_len,
                limit: limits.parquet_metadata_bytes,
            });
        }
        let reader = guarded(path, episode, || SerializedFileReader::new(file))?;
        Ok(Table {
            path: path.to_path_buf(),
            episode,
            reader,
        })
    }

    /// The file's path.
    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Rows in the file.
    pub(crate) fn num_rows(&self) -> u64 {
        u64::try_from(self.reader.metadata().file_metadata().num_rows()).unwrap_or(0)
    }

    /// The names of the top-level columns, in the file's order.
    pub(crate) fn columns(&self) -> Vec<String> {
        self.root()
            .get_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    /// A key of the file's metadata (`pandas`, `huggingface`).
    pub(crate) fn metadata_value(&self, key: &str) -> Option<&str> {
        self.reader
            .metadata()
            .file_metadata()
            .key_value_metadata()?
            .iter()
            .find(|kv| kv.key == key)?
            .value
            .as_deref()
    }

    fn root(&self) -> &Type {
        self.reader.metadata().file_metadata().schema()
    }

    /// Calls `each` with the rows `range` (counted from the file's first row, clamped to the
    /// file), holding only the columns named (in the file's order); a column the file lacks is
    /// an error naming the ones it has. Each row group is checked against
    /// [`Limits::row_group_bytes`] before it is read.
    pub(crate) fn for_rows(
        &self,
        columns: &[&str],
        range: Range<u64>,
        limits: &Limits,
        mut each: impl FnMut(u64, Row) -> Result<()>,
    ) -> Result<()> {
        let present = self.columns();
        if let Some(missing) = columns.iter().find(|c| !present.iter().any(|p| p == *c)) {
            return Err(LeRobotError::invalid(
                &self.path,
                self.episode,
                format!("no column {missing:?}; the file has {present:?}"),
            ));
        }
        let fields: Vec<Arc<Type>> = self
            .root()
            .get_fields()
            .iter()
            .filter(|f| columns.contains(&f.name()))
            .cloned()
            .collect();
        let projection = guarded(&self.path, self.episode, || {
            Type::group_type_builder("schema")
                .with_fields(fields)
                .build()
        })?;
        let mut start = 0u64;
        for (group, meta) in self.reader.metadata().row_groups().iter().enumerate() {
            let rows = u64::try_from(meta.num_rows()).unwrap_or(0);
            let group_range = start..start + rows;
            start += rows;
            if group_range.end <= range.start || group_range.start >= range.end {
                continue;
            }
            let bytes = u64::try_from(meta.total_byte_size()).unwrap_or(u64::MAX);
            if bytes > limits.row_group_bytes {
                return Err(LeRobotError::TooLarge {
                    path: self.path.clone(),
                    episode: self.episode,
                    what: format!("row group {group} (bytes uncompressed)"),
                    size: bytes,
                    limit: limits.row_group_bytes,
                });
            }
            let mut failure = None;
            guarded(&self.path, self.episode, || {
                let reader = self.reader.get_row_group(group)?;
                for (offset, row) in reader.get_row_iter(Some(projection.clone()))?.enumerate() {
                    let at = group_range.start + offset as u64;
                    if at < range.start {
                        continue;
                    }
                    if at >= range.end {
                        break;
                    }
                    if let Err(e) = each(at, row?) {
                        failure = Some(e);
                        break;
                    }
                }
                Ok(())
            })?;
            if let Some(e) = failure {
                return Err(e);
            }
        }
        Ok(())
    }
}

/// Runs a call into the parquet decoder, its errors and panics as [`LeRobotError::Parquet`].
fn guarded<T>(
    path: &Path,
    episode: Option<usize>,
    call: impl FnOnce() -> parquet::errors::Result<T>,
) -> Result<T> {
    let error = |message: String| LeRobotError::Parquet {
        path: path.to_path_buf(),
        episode,
        message,
    };
    match catch_unwind(AssertUnwindSafe(call)) {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(e)) => Err(error(e.to_string())),
        Err(panic) => {
            let reason = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "no message".into());
            Err(error(format!(
                "the parquet decoder failed on this file ({reason}): it is corrupt"
            )))
        }
    }
}

/// The field of that column in a row.
pub(crate) fn field<'a>(row: &'a Row, name: &str) -> Option<&'a Field> {
    row.get_column_iter()
        .find(|(key, _)| key.as_str() == name)
        .map(|(_, field)| field)
}

/// An integer field's value.
pub(crate) fn as_i64(field: &Field) -> Option<i64> {
    Some(match *field {
        Field::Byte(v) => v.into(),
        Field::Short(v) => v.into(),
        Field::Int(v) => v.into(),
        Field::Long(v) => v,
        Field::UByte(v) => v.into(),
        Field::UShort(v) => v.into(),
        Field::UInt(v) => v.into(),
        Field::ULong(v) => i64::try_from(v).ok()?,
        _ => return None,
    })
}

/// A number field's value (floats, and integers that a float holds exactly).
pub(crate) fn as_f64(field: &Field) -> Option<f64> {
    match *field {
        Field::Float(v) => Some(v.into()),
        Field::Double(v) => Some(v),
        Field::Float16(v) => Some(v.to_f64()),
        Field::Bool(v) => Some(if v { 1.0 } else { 0.0 }),
        _ => as_i64(field)
            .filter(|v| v.unsigned_abs() < 1 << 53)
            .map(|v| v as f64),
    }
}

/// A list of numbers (a parquet LIST, as pyarrow writes `fixed_size_list<float>[n]`); `None`
/// when it is not a list or an element is not a number (null included).
pub(crate) fn as_f64_list(field: &Field) -> Option<Vec<f64>> {
    match field {
        Field::ListInternal(list) => list.elements().iter().map(as_f64).collect(),
        _ => None,
    }
}

/// A list of strings.
pub(crate) fn as_str_list(field: &Field) -> Option<Vec<String>> {
    match field {
        Field::ListInternal(list) => list
            .elements()
            .iter()
            .map(|f| match f {
                Field::Str(s) => Some(s.clone()),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

/// A field's kind in words, for errors.
pub(crate) fn kind(field: &Field) -> &'static str {
    match field {
        Field::Null => "null",
        Field::Bool(_) => "a boolean",
        Field::Str(_) => "a string",
        Field::Bytes(_) => "bytes",
        Field::Group(_) => "a struct",
        Field::ListInternal(_) => "a list",
        Field::MapInternal(_) => "a map",
        Field::Float(_) | Field::Double(_) | Field::Float16(_) | Field::Decimal(_) => "a float",
        _ => "an integer or time",
    }
}

//! Parquet files as LeRobot (through pyarrow) writes them, with the `parquet` crate's column
//! writers: the schema is built from the column kinds below, each column chunk is written with
//! its definition and repetition levels, and the footer carries the key-value metadata pyarrow
//! and `datasets` read back (`huggingface` for the features, `pandas` for an index column).
//!
//! Only the shapes LeRobot's tables use are here: optional int64, float and string columns,
//! lists of floats or strings, and the image struct `{bytes: binary, path: string}`.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical};
use parquet::column::writer::ColumnWriter;
use parquet::data_type::ByteArray;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::{Type, TypePtr};

use crate::error::{LeRobotError, Result};

/// The kind of one column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kind {
    /// `optional int64`.
    Int64,
    /// `optional float` (f32).
    Float,
    /// `optional binary (STRING)`.
    Text,
    /// A list of f32, `optional group (LIST) { repeated group list { optional float element } }`.
    FloatList,
    /// A list of strings.
    TextList,
    /// `optional group { optional binary bytes; optional binary path (STRING) }`: an image
    /// feature of `datasets` (PNG bytes and a file name).
    Image,
}

/// One column's values for the rows of a row group.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Values {
    /// [`Kind::Int64`].
    Int64(Vec<i64>),
    /// [`Kind::Float`].
    Float(Vec<f32>),
    /// [`Kind::Text`].
    Text(Vec<String>),
    /// [`Kind::FloatList`]: one list per row.
    FloatList(Vec<Vec<f32>>),
    /// [`Kind::TextList`]: one list per row.
    TextList(Vec<Vec<String>>),
    /// [`Kind::Image`]: the encoded bytes and the file name of each row.
    Image(Vec<(Vec<u8>, String)>),
}

impl Values {
    fn rows(&self) -> usize {
        match self {
            Values::Int64(v) => v.len(),
            Values::Float(v) => v.len(),
            Values::Text(v) => v.len(),
            Values::FloatList(v) => v.len(),
            Values::TextList(v) => v.len(),
            Values::Image(v) => v.len(),
        }
    }

    fn kind(&self) -> Kind {
        match self {
            Values::Int64(_) => Kind::Int64,
            Values::Float(_) => Kind::Float,
            Values::Text(_) => Kind::Text,
            Values::FloatList(_) => Kind::FloatList,
            Values::TextList(_) => Kind::TextList,
            Values::Image(_) => Kind::Image,
        }
    }
}

fn leaf(name: &str, physical: Physical, logical: Option<LogicalType>) -> Result<TypePtr> {
    Type::primitive_type_builder(name, physical)
        .with_repetition(Repetition::OPTIONAL)
        .with_logical_type(logical)
        .build()
        .map(Arc::new)
        .map_err(|e| schema_error(name, &e))
}

fn schema_error(name: &str, err: &parquet::errors::ParquetError) -> LeRobotError {
    LeRobotError::Parquet {
        path: PathBuf::from(name),
        episode: None,
        message: format!("cannot build the column's schema ({err})"),
    }
}

fn list_of(name: &str, element: TypePtr) -> Result<TypePtr> {
    let list = Type::group_type_builder("list")
        .with_repetition(Repetition::REPEATED)
        .with_fields(vec![element])
        .build()
        .map_err(|e| schema_error(name, &e))?;
    Type::group_type_builder(name)
        .with_repetition(Repetition::OPTIONAL)
        .with_logical_type(Some(LogicalType::List))
        .with_fields(vec![Arc::new(list)])
        .build()
        .map(Arc::new)
        .map_err(|e| schema_error(name, &e))
}

fn column_type(name: &str, kind: Kind) -> Result<TypePtr> {
    match kind {
        Kind::Int64 => leaf(name, Physical::INT64, None),
        Kind::Float => leaf(name, Physical::FLOAT, None),
        Kind::Text => leaf(name, Physical::BYTE_ARRAY, Some(LogicalType::String)),
        Kind::FloatList => list_of(name, leaf("element", Physical::FLOAT, None)?),
        Kind::TextList => list_of(
            name,
            leaf("element", Physical::BYTE_ARRAY, Some(LogicalType::String))?,
        ),
        Kind::Image => Type::group_type_builder(name)
            .with_repetition(Repetition::OPTIONAL)
            .with_fields(vec![
                leaf("bytes", Physical::BYTE_ARRAY, None)?,
                leaf("path", Physical::BYTE_ARRAY, Some(LogicalType::String))?,
            ])
            .build()
            .map(Arc::new)
            .map_err(|e| schema_error(name, &e)),
    }
}

/// A parquet file being written, one row group at a time.
pub(crate) struct TableWriter {
    path: PathBuf,
    columns: Vec<(String, Kind)>,
    writer: SerializedFileWriter<File>,
}

impl TableWriter {
    /// Creates `path` with these columns, snappy-compressed (as pyarrow writes LeRobot's
    /// files), and `metadata` as the footer's key-value pairs.
    pub(crate) fn create(
        path: &Path,
        columns: &[(&str, Kind)],
        metadata: Vec<(String, String)>,
    ) -> Result<TableWriter> {
        let fields = columns
            .iter()
            .map(|&(name, kind)| column_type(name, kind))
            .collect::<Result<Vec<_>>>()?;
        let schema = Type::group_type_builder("schema")
            .with_fields(fields)
            .build()
            .map_err(|e| schema_error("schema", &e))?;
        let properties = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_created_by(format!("llarva-lerobot {}", env!("CARGO_PKG_VERSION")))
            .set_key_value_metadata(Some(
                metadata
                    .into_iter()
                    .map(|(k, v)| KeyValue::new(k, v))
                    .collect(),
            ))
            .build();
        let file = File::create(path).map_err(|e| LeRobotError::io(path, "cannot create", &e))?;
        let writer = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(properties))
            .map_err(|e| parquet_error(path, &e))?;
        Ok(TableWriter {
            path: path.to_path_buf(),
            columns: columns.iter().map(|&(n, k)| (n.to_string(), k)).collect(),
            writer,
        })
    }

    /// Bytes written so far (the row groups closed).
    pub(crate) fn bytes_written(&self) -> usize {
        self.writer.bytes_written()
    }

    /// Writes one row group: `values` holds one entry per column, in the schema's order, each
    /// with the same number of rows.
    pub(crate) fn write_row_group(&mut self, values: &[Values]) -> Result<()> {
        let path = self.path.clone();
        if values.len() != self.columns.len() {
            return Err(LeRobotError::invalid(
                &path,
                None,
                format!(
                    "{} columns given for {} in the schema",
                    values.len(),
                    self.columns.len()
                ),
            ));
        }
        let rows = values.first().map_or(0, Values::rows);
        for ((name, kind), column) in self.columns.iter().zip(values) {
            if column.kind() != *kind || column.rows() != rows {
                return Err(LeRobotError::invalid(
                    &path,
                    None,
                    format!(
                        "column {name}: {:?} of {} rows given where the schema has {kind:?} and the row group {rows} rows",
                        column.kind(),
                        column.rows()
                    ),
                ));
            }
        }
        let fail = |e: parquet::errors::ParquetError| parquet_error(&path, &e);
        let mut group = self.writer.next_row_group().map_err(fail)?;
        for column in values {
            for leaf in leaves(column) {
                let mut writer = group
                    .next_column()
                    .map_err(fail)?
                    .ok_or_else(|| LeRobotError::invalid(&path, None, "fewer leaves than data"))?;
                leaf.write(writer.untyped()).map_err(fail)?;
                writer.close().map_err(fail)?;
            }
        }
        group.close().map_err(fail)?;
        Ok(())
    }

    /// Writes the footer and closes the file, its data on disk (`sync_all`).
    pub(crate) fn finish(self) -> Result<()> {
        let path = self.path;
        let file = self
            .writer
            .into_inner()
            .map_err(|e| parquet_error(&path, &e))?;
        file.sync_all()
            .map_err(|e| LeRobotError::io(&path, "cannot flush", &e))
    }
}

fn parquet_error(path: &Path, err: &parquet::errors::ParquetError) -> LeRobotError {
    LeRobotError::Parquet {
        path: path.to_path_buf(),
        episode: None,
        message: format!("cannot write ({err})"),
    }
}

/// One leaf column's values with their levels.
enum Leaf {
    Int64(Vec<i64>, Vec<i16>),
    Float(Vec<f32>, Vec<i16>, Option<Vec<i16>>),
    Bytes(Vec<ByteArray>, Vec<i16>, Option<Vec<i16>>),
}

impl Leaf {
    fn write(self, writer: &mut ColumnWriter<'_>) -> parquet::errors::Result<()> {
        let mismatch = || parquet::errors::ParquetError::General("a leaf of another type".into());
        match (self, writer) {
            (Leaf::Int64(v, d), ColumnWriter::Int64ColumnWriter(w)) => {
                w.write_batch(&v, Some(&d), None)?;
            }
            (Leaf::Float(v, d, r), ColumnWriter::FloatColumnWriter(w)) => {
                w.write_batch(&v, Some(&d), r.as_deref())?;
            }
            (Leaf::Bytes(v, d, r), ColumnWriter::ByteArrayColumnWriter(w)) => {
                w.write_batch(&v, Some(&d), r.as_deref())?;
            }
            _ => return Err(mismatch()),
        }
        Ok(())
    }
}

/// The levels of a list column: every row present; an empty list is definition level 1 and
/// no value, an element definition level 3 (the optional group, the repeated group, the
/// optional element), repetition 0 at a row's first element and 1 after.
fn list_levels(lengths: impl Iterator<Item = usize>) -> (Vec<i16>, Vec<i16>) {
    let (mut def, mut rep) = (Vec::new(), Vec::new());
    for n in lengths {
        if n == 0 {
            def.push(1);
            rep.push(0);
        }
        for i in 0..n {
            def.push(3);
            rep.push(i16::from(i > 0));
        }
    }
    (def, rep)
}

fn leaves(column: &Values) -> Vec<Leaf> {
    match column {
        Values::Int64(v) => vec![Leaf::Int64(v.clone(), vec![1; v.len()])],
        Values::Float(v) => vec![Leaf::Float(v.clone(), vec![1; v.len()], None)],
        Values::Text(v) => vec![Leaf::Bytes(
            v.iter().map(|s| ByteArray::from(s.as_str())).collect(),
            vec![1; v.len()],
            None,
        )],
        Values::FloatList(rows) => {
            let (def, rep) = list_levels(rows.iter().map(Vec::len));
            vec![Leaf::Float(rows.concat(), def, Some(rep))]
        }
        Values::TextList(rows) => {
            let (def, rep) = list_levels(rows.iter().map(Vec::len));
            let values = rows
                .iter()
                .flatten()
                .map(|s| ByteArray::from(s.as_str()))
                .collect();
            vec![Leaf::Bytes(values, def, Some(rep))]
        }
        Values::Image(rows) => vec![
            Leaf::Bytes(
                rows.iter()
                    .map(|(b, _)| ByteArray::from(b.clone()))
                    .collect(),
                vec![2; rows.len()],
                None,
            ),
            Leaf::Bytes(
                rows.iter()
                    .map(|(_, p)| ByteArray::from(p.as_str()))
                    .collect(),
                vec![2; rows.len()],
                None,
            ),
        ],
    }
}

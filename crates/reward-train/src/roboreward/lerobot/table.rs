//! Parquet tables of a LeRobot dataset, read row by row through the `parquet` crate's record
//! reader with only the columns asked for.
//!
//! The tables are metadata (episode indices, timestamps, rewards, a few episodes' rows), small
//! enough that rows of dynamic [`Field`]s are simpler than Arrow arrays and keep the build
//! free of the Arrow crates.

use std::path::{Path, PathBuf};

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use parquet::schema::types::Type;

use super::LeRobotError;

/// The chosen columns of one parquet file, row by row.
#[derive(Debug)]
pub struct Table {
    /// The file.
    pub path: PathBuf,
    /// The names of the columns read, in the order of each row's fields.
    pub columns: Vec<String>,
    /// The rows.
    pub rows: Vec<Vec<Field>>,
}

impl Table {
    /// Reads the columns of `path` named in `wanted` that the file has (see [`Table::column`]).
    pub fn read(path: &Path, wanted: &[&str]) -> Result<Self, LeRobotError> {
        let bad = |reason: String| LeRobotError::invalid(path, reason);
        let file = std::fs::File::open(path).map_err(|e| bad(format!("cannot open: {e}")))?;
        let reader = SerializedFileReader::new(file)
            .map_err(|e| bad(format!("not a readable parquet file: {e}")))?;
        let schema = reader.metadata().file_metadata().schema();
        let fields: Vec<_> = schema
            .get_fields()
            .iter()
            .filter(|f| wanted.contains(&f.name()))
            .cloned()
            .collect();
        let columns = fields.iter().map(|f| f.name().to_string()).collect();
        let projection = Type::group_type_builder(schema.name())
            .with_fields(fields)
            .build()
            .map_err(|e| bad(e.to_string()))?;
        let rows = reader
            .get_row_iter(Some(projection))
            .map_err(|e| bad(e.to_string()))?
            .map(|row| {
                row.map(|r| r.into_columns().into_iter().map(|(_, f)| f).collect())
                    .map_err(|e| bad(format!("cannot read a row: {e}")))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            path: path.to_path_buf(),
            columns,
            rows,
        })
    }

    /// Position of a column in each row, if the file has it.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Position of a column that must be there.
    pub fn require(&self, name: &str) -> Result<usize, LeRobotError> {
        self.column(name)
            .ok_or_else(|| LeRobotError::invalid(&self.path, format!("has no column {name:?}")))
    }
}

/// A number (a one-element list, as some writers store `shape [1]` features, counts too).
pub fn number(field: &Field) -> Option<f64> {
    Some(match field {
        Field::Bool(b) => f64::from(u8::from(*b)),
        Field::Byte(v) => f64::from(*v),
        Field::Short(v) => f64::from(*v),
        Field::Int(v) => f64::from(*v),
        Field::Long(v) => *v as f64,
        Field::UByte(v) => f64::from(*v),
        Field::UShort(v) => f64::from(*v),
        Field::UInt(v) => f64::from(*v),
        Field::ULong(v) => *v as f64,
        Field::Float(v) => f64::from(*v),
        Field::Double(v) => *v,
        Field::ListInternal(list) if list.elements().len() == 1 => {
            return number(&list.elements()[0]);
        }
        _ => return None,
    })
}

/// A non-negative integer.
pub fn index(field: &Field) -> Option<u64> {
    number(field)
        .filter(|v| *v >= 0.0 && v.fract() == 0.0)
        .map(|v| v as u64)
}

/// A string.
pub fn text(field: &Field) -> Option<&str> {
    match field {
        Field::Str(s) => Some(s),
        _ => None,
    }
}

/// A list of strings.
pub fn texts(field: &Field) -> Option<Vec<String>> {
    match field {
        Field::ListInternal(list) => list
            .elements()
            .iter()
            .map(|f| text(f).map(str::to_string))
            .collect(),
        _ => None,
    }
}

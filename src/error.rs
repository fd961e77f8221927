//! Errors that name where the problem is and what to do about it.
//!
//! Every reader reports bad input as an [`InputError`]: the file, the line (1-based, as an editor
//! shows it) and the column or dataset where it was found, what was expected and what was found.
//! It renders as `path:line: column 'x': message`, the form editors and terminals link to.

use std::fmt;
use std::path::{Path, PathBuf};

/// What kind of problem an [`InputError`] is, for callers (and tests) that need to tell them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputErrorKind {
    /// The file could not be opened or read.
    Io,
    /// The file's structure is wrong: missing or extra columns, bad header, not the format expected.
    Format,
    /// A value could not be parsed, or is NaN/infinite.
    Value,
    /// Two records have the same id.
    Duplicate,
    /// A record refers to something that does not exist (a grain, a boundary).
    Reference,
    /// A value is out of its physical range (a zero volume, a non-unit normal, …).
    Physics,
    /// A unit is missing or unknown.
    Unit,
}

/// Bad input, located precisely.
#[derive(Debug, Clone, PartialEq)]
pub struct InputError {
    /// What kind of problem it is.
    pub kind: InputErrorKind,
    /// The file (or `<generated>` / `<command line>` for input not read from a file).
    pub file: PathBuf,
    /// 1-based line (or row) number, where it applies.
    pub line: Option<usize>,
    /// The column, key or dataset path, where it applies.
    pub column: Option<String>,
    /// What is wrong and, where it helps, what to do.
    pub message: String,
}

impl InputError {
    /// A new error of `kind` in `file`.
    pub fn new(kind: InputErrorKind, file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        InputError {
            kind,
            file: file.as_ref().to_path_buf(),
            line: None,
            column: None,
            message: message.into(),
        }
    }
    /// The same error at `line`.
    pub fn at_line(mut self, line: usize) -> Self {
        self.line = Some(line);
        self
    }
    /// The same error in `column`.
    pub fn in_column(mut self, column: impl Into<String>) -> Self {
        self.column = Some(column.into());
        self
    }
    /// An I/O error on `file`.
    pub fn io(file: impl AsRef<Path>, err: &std::io::Error) -> Self {
        InputError::new(InputErrorKind::Io, file, format!("cannot read: {err}"))
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
        }
        write!(f, ": ")?;
        if let Some(col) = &self.column {
            write!(f, "column '{col}': ")?;
        }
        f.write_str(&self.message)
    }
}

impl std::error::Error for InputError {}

/// The file name used for input that did not come from a file.
pub const GENERATED: &str = "<generated>";

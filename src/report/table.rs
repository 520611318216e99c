//! A table as the report builds it, before it is rendered to any format.

use serde::Serialize;

/// A rendered-independent table: title, column headers, rows of formatted cells, caption.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    /// Identifier, e.g. `1` or `3b`; CSV files are named `table<id>.csv`.
    pub id: String,
    /// Title line.
    pub title: String,
    /// Column headers.
    pub header: Vec<String>,
    /// Rows of cells.
    pub rows: Vec<Vec<String>>,
    /// What the numbers are and how they were computed.
    pub caption: String,
}

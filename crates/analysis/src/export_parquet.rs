//! The Parquet side of [`crate::export`]: the rows gathered into typed Arrow columns and
//! written a row group at a time (memory bounded by [`ROWS_PER_GROUP`] rows).

use crate::export::{ExportError, Kind};
use arrow_array::{
    builder::{BooleanBuilder, Float64Builder, Int64Builder, StringBuilder},
    ArrayRef, RecordBatch,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::{arrow::ArrowWriter, file::properties::WriterProperties};
use serde_json::Value;
use std::{io::Write, sync::Arc};

/// Rows per row group (and per Arrow batch held in memory).
pub const ROWS_PER_GROUP: usize = 65_536;

enum Column {
    Float(Float64Builder),
    Int(Int64Builder),
    Bool(BooleanBuilder),
    Text(StringBuilder),
}

impl Column {
    fn new(k: Kind) -> Column {
        match k {
            Kind::Float => Column::Float(Float64Builder::new()),
            Kind::Int => Column::Int(Int64Builder::new()),
            Kind::Bool => Column::Bool(BooleanBuilder::new()),
            Kind::Text => Column::Text(StringBuilder::new()),
        }
    }

    /// Appends `v` (a value of another kind is null and counted in `mismatched`).
    fn push(&mut self, v: Option<&Value>, mismatched: &mut u64) {
        let v = v.filter(|v| !v.is_null());
        match self {
            Column::Float(b) => match v.map(Value::as_f64) {
                Some(Some(x)) => b.append_value(x),
                Some(None) => {
                    *mismatched += 1;
                    b.append_null();
                }
                None => b.append_null(),
            },
            Column::Int(b) => match v.map(|v| v.as_i64()) {
                Some(Some(x)) => b.append_value(x),
                Some(None) => {
                    *mismatched += 1;
                    b.append_null();
                }
                None => b.append_null(),
            },
            Column::Bool(b) => match v.map(Value::as_bool) {
                Some(Some(x)) => b.append_value(x),
                Some(None) => {
                    *mismatched += 1;
                    b.append_null();
                }
                None => b.append_null(),
            },
            Column::Text(b) => match v {
                Some(Value::String(s)) => b.append_value(s),
                Some(other) => b.append_value(other.to_string()),
                None => b.append_null(),
            },
        }
    }

    fn finish(&mut self) -> ArrayRef {
        match self {
            Column::Float(b) => Arc::new(b.finish()),
            Column::Int(b) => Arc::new(b.finish()),
            Column::Bool(b) => Arc::new(b.finish()),
            Column::Text(b) => Arc::new(b.finish()),
        }
    }
}

fn data_type(k: Kind) -> DataType {
    match k {
        Kind::Float => DataType::Float64,
        Kind::Int => DataType::Int64,
        Kind::Bool => DataType::Boolean,
        Kind::Text => DataType::Utf8,
    }
}

/// Writes the export's rows as one Parquet file.
pub(crate) struct ParquetSink<W: Write + Send> {
    out: Option<W>,
    writer: Option<ArrowWriter<W>>,
    schema: Option<Arc<Schema>>,
    topic: Option<StringBuilder>,
    columns: Vec<Column>,
    rows: usize,
    /// Values of another type than their column's (written as null).
    pub(crate) mismatched: u64,
}

fn parquet_error(e: impl std::fmt::Display) -> ExportError {
    ExportError::Parquet(e.to_string())
}

impl<W: Write + Send> ParquetSink<W> {
    pub(crate) fn new(out: W) -> Self {
        ParquetSink {
            out: Some(out),
            writer: None,
            schema: None,
            topic: None,
            columns: Vec::new(),
            rows: 0,
            mismatched: 0,
        }
    }

    fn flush(&mut self) -> Result<(), ExportError> {
        let (Some(w), Some(schema)) = (self.writer.as_mut(), self.schema.as_ref()) else {
            return Ok(());
        };
        let mut arrays: Vec<ArrayRef> = Vec::new();
        if let Some(t) = self.topic.as_mut() {
            arrays.push(Arc::new(t.finish()));
        }
        arrays.extend(self.columns.iter_mut().map(Column::finish));
        let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(parquet_error)?;
        w.write(&batch).map_err(parquet_error)?;
        w.flush().map_err(parquet_error)?;
        self.rows = 0;
        Ok(())
    }
}

impl<W: Write + Send> crate::export::RowSink for ParquetSink<W> {
    fn start(&mut self, multi: bool, header: &[String], kinds: &[Kind]) -> Result<(), ExportError> {
        let mut fields = Vec::new();
        if multi {
            fields.push(Field::new("topic", DataType::Utf8, false));
            self.topic = Some(StringBuilder::new());
        }
        for (h, k) in header.iter().zip(kinds) {
            fields.push(Field::new(h, data_type(*k), true));
        }
        self.columns = kinds.iter().map(|k| Column::new(*k)).collect();
        let schema = Arc::new(Schema::new(fields));
        let props = WriterProperties::builder()
            .set_max_row_group_row_count(Some(ROWS_PER_GROUP))
            .set_created_by(format!("pumpbench {}", env!("CARGO_PKG_VERSION")))
            .build();
        let out = self
            .out
            .take()
            .ok_or_else(|| ExportError::Parquet("started twice".into()))?;
        self.writer =
            Some(ArrowWriter::try_new(out, schema.clone(), Some(props)).map_err(parquet_error)?);
        self.schema = Some(schema);
        Ok(())
    }

    fn row(&mut self, topic: Option<&str>, cells: &[Option<Value>]) -> Result<(), ExportError> {
        if let (Some(b), Some(t)) = (self.topic.as_mut(), topic) {
            b.append_value(t);
        }
        for (c, v) in self.columns.iter_mut().zip(cells) {
            c.push(v.as_ref(), &mut self.mismatched);
        }
        self.rows += 1;
        if self.rows >= ROWS_PER_GROUP {
            self.flush()?;
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<(), ExportError> {
        if self.rows > 0 {
            self.flush()?;
        }
        if let Some(w) = self.writer.take() {
            let mut out = w.into_inner().map_err(parquet_error)?;
            out.flush()?;
        }
        Ok(())
    }
}

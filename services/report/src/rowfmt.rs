//! A CSV row writer for the trace's flat rows ([`crate::TraceRow`], [`crate::InputRow`]):
//! serde's derive gives the fields in order, this writes them comma-separated into one reused
//! buffer. It writes the bytes the `csv` crate writes for these rows (the tests compare both on
//! random rows) at a fraction of the cost: no per-field quoting state machine, integers
//! through `itoa`, floats as their `serialize_with` formatter gives them. A row costs no
//! allocation once the buffer has grown to its capacity.
//!
//! Only what flat rows hold is supported: integers, floats, bools, strings (quoted as the csv
//! crate quotes them: when they hold a comma, a quote, CR or LF), options (None: an empty
//! field), and one level of struct.

use serde::ser::{self, Impossible, Serialize};
use std::io::Write;

/// Why a row could not be written: the sink failed, or the row has a shape this writer does
/// not write (a nested struct, a sequence, a map).
#[derive(Debug)]
pub enum RowError {
    Io(std::io::Error),
    Shape(String),
}

impl std::fmt::Display for RowError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RowError::Io(e) => write!(f, "{e}"),
            RowError::Shape(s) => write!(f, "not a flat CSV row: {s}"),
        }
    }
}

impl std::error::Error for RowError {}

impl ser::Error for RowError {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        RowError::Shape(msg.to_string())
    }
}

impl From<RowError> for std::io::Error {
    fn from(e: RowError) -> Self {
        match e {
            RowError::Io(e) => e,
            RowError::Shape(s) => std::io::Error::other(s),
        }
    }
}

/// Buffered rows over `inner`: written out when the buffer passes its capacity, and on
/// [`RowWriter::flush`].
pub struct RowWriter<W: Write> {
    buf: Vec<u8>,
    capacity: usize,
    inner: W,
}

impl<W: Write> RowWriter<W> {
    pub fn with_capacity(capacity: usize, inner: W) -> Self {
        // room for one more row past the capacity before it is written out
        RowWriter { buf: Vec::with_capacity(capacity + 4096), capacity, inner }
    }

    /// The header line: the row type's field names.
    pub fn write_header<T: Serialize>(&mut self, row: &T) -> std::io::Result<()> {
        row.serialize(&mut Fields { out: &mut self.buf, first: true, names: true })?;
        self.end_line()
    }

    /// One row.
    pub fn write_row<T: Serialize>(&mut self, row: &T) -> std::io::Result<()> {
        row.serialize(&mut Fields { out: &mut self.buf, first: true, names: false })?;
        self.end_line()
    }

    fn end_line(&mut self) -> std::io::Result<()> {
        self.buf.push(b'\n');
        if self.buf.len() >= self.capacity {
            self.inner.write_all(&self.buf)?;
            self.buf.clear();
        }
        Ok(())
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.inner.write_all(&self.buf)?;
        self.buf.clear();
        self.inner.flush()
    }

    pub fn get_ref(&self) -> &W {
        &self.inner
    }

    /// Flushes and returns `inner`.
    pub fn into_inner(mut self) -> std::io::Result<W> {
        self.flush()?;
        Ok(self.inner)
    }
}

/// Writes one record's fields (or, with `names`, their names).
struct Fields<'a> {
    out: &'a mut Vec<u8>,
    first: bool,
    names: bool,
}

impl Fields<'_> {
    fn sep(&mut self) {
        if !self.first {
            self.out.push(b',');
        }
        self.first = false;
    }

    fn text(&mut self, s: &[u8]) {
        if s.iter().any(|&c| matches!(c, b',' | b'"' | b'\n' | b'\r')) {
            self.out.push(b'"');
            for &c in s {
                if c == b'"' {
                    self.out.push(b'"');
                }
                self.out.push(c);
            }
            self.out.push(b'"');
        } else {
            self.out.extend_from_slice(s);
        }
    }

    fn int(&mut self, v: impl itoa::Integer) {
        self.out.extend_from_slice(itoa::Buffer::new().format(v).as_bytes());
    }
}

fn shape<T>(what: &str) -> Result<T, RowError> {
    Err(RowError::Shape(what.into()))
}

impl<'a, 'b> ser::Serializer for &'a mut Fields<'b> {
    type Ok = ();
    type Error = RowError;
    type SerializeSeq = Impossible<(), RowError>;
    type SerializeTuple = Impossible<(), RowError>;
    type SerializeTupleStruct = Impossible<(), RowError>;
    type SerializeTupleVariant = Impossible<(), RowError>;
    type SerializeMap = Impossible<(), RowError>;
    type SerializeStruct = Self;
    type SerializeStructVariant = Impossible<(), RowError>;

    fn serialize_bool(self, v: bool) -> Result<(), RowError> {
        self.out.extend_from_slice(if v { b"true" } else { b"false" });
        Ok(())
    }
    fn serialize_i8(self, v: i8) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_i16(self, v: i16) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_i32(self, v: i32) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_i64(self, v: i64) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_u8(self, v: u8) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_u16(self, v: u16) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_u32(self, v: u32) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_u64(self, v: u64) -> Result<(), RowError> {
        self.int(v);
        Ok(())
    }
    fn serialize_f32(self, v: f32) -> Result<(), RowError> {
        self.serialize_f64(v as f64)
    }
    /// A bare float as the csv crate writes it (ryu); the rows' floats have their own
    /// `serialize_with`.
    fn serialize_f64(self, v: f64) -> Result<(), RowError> {
        self.out.extend_from_slice(ryu::Buffer::new().format(v).as_bytes());
        Ok(())
    }
    fn serialize_char(self, v: char) -> Result<(), RowError> {
        self.text(v.encode_utf8(&mut [0; 4]).as_bytes());
        Ok(())
    }
    fn serialize_str(self, v: &str) -> Result<(), RowError> {
        self.text(v.as_bytes());
        Ok(())
    }
    fn serialize_bytes(self, v: &[u8]) -> Result<(), RowError> {
        self.text(v);
        Ok(())
    }
    fn serialize_none(self) -> Result<(), RowError> {
        Ok(())
    }
    fn serialize_some<T: ?Sized + Serialize>(self, v: &T) -> Result<(), RowError> {
        v.serialize(self)
    }
    fn serialize_unit(self) -> Result<(), RowError> {
        Ok(())
    }
    fn serialize_unit_struct(self, _: &'static str) -> Result<(), RowError> {
        Ok(())
    }
    fn serialize_unit_variant(self, _: &'static str, _: u32, variant: &'static str) -> Result<(), RowError> {
        self.text(variant.as_bytes());
        Ok(())
    }
    fn serialize_newtype_struct<T: ?Sized + Serialize>(self, _: &'static str, v: &T) -> Result<(), RowError> {
        v.serialize(self)
    }
    fn serialize_newtype_variant<T: ?Sized + Serialize>(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: &T,
    ) -> Result<(), RowError> {
        shape("an enum variant with data")
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, RowError> {
        shape("a sequence")
    }
    fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, RowError> {
        shape("a tuple")
    }
    fn serialize_tuple_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeTupleStruct, RowError> {
        shape("a tuple struct")
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeTupleVariant, RowError> {
        shape("a tuple variant")
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, RowError> {
        shape("a map")
    }
    fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self, RowError> {
        Ok(self)
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        _: usize,
    ) -> Result<Self::SerializeStructVariant, RowError> {
        shape("a struct variant")
    }
}

impl<'a, 'b> ser::SerializeStruct for &'a mut Fields<'b> {
    type Ok = ();
    type Error = RowError;

    fn serialize_field<T: ?Sized + Serialize>(&mut self, key: &'static str, v: &T) -> Result<(), RowError> {
        self.sep();
        if self.names {
            self.text(key.as_bytes());
            Ok(())
        } else {
            v.serialize(&mut **self)
        }
    }

    fn end(self) -> Result<(), RowError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{InputRow, TraceRow};

    fn csv_crate<T: Serialize>(rows: &[T]) -> Vec<u8> {
        let mut w = csv::WriterBuilder::new().has_headers(true).from_writer(Vec::new());
        for r in rows {
            w.serialize(r).unwrap();
        }
        w.into_inner().unwrap()
    }

    fn ours<T: Serialize + Default>(rows: &[T]) -> Vec<u8> {
        let mut w = RowWriter::with_capacity(1000, Vec::new());
        w.write_header(&T::default()).unwrap();
        for r in rows {
            w.write_row(r).unwrap();
        }
        w.into_inner().unwrap()
    }

    fn rng(seed: u64) -> impl FnMut() -> u64 {
        let mut s = seed;
        move || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            s.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
    }

    /// Random bit patterns and edge values in every field: the csv crate's bytes.
    #[test]
    fn rows_are_the_csv_crates_bytes() {
        let mut next = rng(7);
        let edges = [0.0, -0.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e-7, 5e-324, 1e300, 0.5];
        let mut f = |i: usize| {
            let r = next();
            if i % 5 == 0 {
                edges[(r % edges.len() as u64) as usize]
            } else {
                f64::from_bits(r)
            }
        };
        let mut trace = Vec::new();
        let mut inputs = Vec::new();
        let mut n = rng(11);
        for i in 0..3000 {
            trace.push(TraceRow {
                t_s: f(i),
                ref_rad: f(i + 1),
                theta_m_rad: f(i + 2),
                theta_l_rad: f(i + 3),
                omega_m_rad_s: f(i + 4),
                tau_m_nm: f(i + 5),
                tau_t_nm: f(i + 6),
                tau_f_hat_nm: f(i + 7),
                tau_ext_nm: f(i + 8),
                tau_g_nm: f(i + 9),
                tau_f_nm: f(i),
                tau_t_meas_nm: f(i + 1),
                omega_l_rad_s: f(i + 2),
                e_v: f(i + 3),
                cmd_diag0: f(i + 4),
                cmd_diag1: f(i),
                cmd_diag2: f(i + 1),
                cmd_diag3: f(i + 2),
                cycle: n(),
                cmd_cycle: n() >> (i % 64),
                flags: n() as u32,
                cmd_flags: (n() >> 40) as u32,
                cmd_generation: i as u32,
                est_flags: 0,
            });
            inputs.push(InputRow {
                cycle: n(),
                motor_encoder_counts: n() as i64,
                te_incremental_counts: -(n() as i64 >> (i % 64)),
                te_absolute_counts: i64::MIN + i as i64,
                aux0_counts: 0,
                cmd_cycle: u64::MAX - i as u64,
                cmd_flags: n() as u32,
                cmd_generation: 1,
                cmd_tau_m_nm: f(i),
                cmd_e_v: f(i + 1),
                tau_f_hat_nm: f(i + 2),
                tau_t_meas_nm: f(i + 3),
                flags: 4,
            });
        }
        assert_eq!(String::from_utf8(ours(&trace)).unwrap(), String::from_utf8(csv_crate(&trace)).unwrap());
        assert_eq!(ours(&inputs), csv_crate(&inputs));
    }

    #[derive(serde::Serialize, Default)]
    struct Texts {
        a: String,
        b: Option<u32>,
        c: bool,
        d: f64,
    }

    #[test]
    fn text_fields_are_quoted_as_the_csv_crate_quotes_them() {
        let rows: Vec<Texts> = ["plain", "with,comma", "with \"quote\"", "line\nfeed", "cr\r", "ü"]
            .iter()
            .enumerate()
            .map(|(i, s)| Texts {
                a: s.to_string(),
                b: (i % 2 == 0).then_some(i as u32),
                c: i % 3 == 0,
                d: i as f64 / 3.0,
            })
            .collect();
        assert_eq!(String::from_utf8(ours(&rows)).unwrap(), String::from_utf8(csv_crate(&rows)).unwrap());
    }
}

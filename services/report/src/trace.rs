//! `trace.csv`: one row per control cycle, written by the non-real-time recorder from the
//! plant's truth topic.

use crate::float::display;
use backdrive_types::PlantTruth;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

/// One row of `trace.csv`; the fields are its columns, in order, by name. `flags` are the
/// plant's bits of the cycle (`MISSED`, `WATCHDOG`) with the applied command's, `cmd_flags`
/// the applied command's own, `est_flags` those of the estimate behind the applied command:
/// `TORQUE_DISAGREE`, `TORQUE_UNTRUSTED` and the sensor-reader's `FAULT_RATE` /
/// `FAULT_RANGE` / `FAULT_NAN` of a refused sample (the controller keeps them on its held and
/// safe outputs), see `backdrive_types::flags`. Floats are written in `{}` Display
/// (shortest round-trip, never an exponent): deterministic, two simulated runs give the same
/// bytes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    /// Simulated time of the start of cycle k (s).
    #[serde(serialize_with = "display")]
    pub t_s: f64,
    /// The applied command's reference (motor rad).
    #[serde(serialize_with = "display")]
    pub ref_rad: f64,
    #[serde(serialize_with = "display")]
    pub theta_m_rad: f64,
    #[serde(serialize_with = "display")]
    pub theta_l_rad: f64,
    #[serde(serialize_with = "display")]
    pub omega_m_rad_s: f64,
    /// Motor torque applied during the cycle (after saturation and watchdog) (Nm).
    #[serde(serialize_with = "display")]
    pub tau_m_nm: f64,
    /// True joint torque (Nm).
    #[serde(serialize_with = "display")]
    pub tau_t_nm: f64,
    /// The applied command's friction estimate (Nm).
    #[serde(serialize_with = "display")]
    pub tau_f_hat_nm: f64,
    /// External torque on the link (Nm).
    #[serde(serialize_with = "display")]
    pub tau_ext_nm: f64,
    /// Gravity torque on the link (Nm).
    #[serde(serialize_with = "display")]
    pub tau_g_nm: f64,
    /// True friction torque (Nm, motor side).
    #[serde(serialize_with = "display")]
    pub tau_f_nm: f64,
    /// The applied command's measured joint torque (Nm).
    #[serde(serialize_with = "display")]
    pub tau_t_meas_nm: f64,
    #[serde(serialize_with = "display")]
    pub omega_l_rad_s: f64,
    /// Motor voltage applied during the cycle (V), voltage-driven joints.
    #[serde(serialize_with = "display")]
    pub e_v: f64,
    /// The applied command's diagnostics.
    #[serde(serialize_with = "display")]
    pub cmd_diag0: f64,
    #[serde(serialize_with = "display")]
    pub cmd_diag1: f64,
    #[serde(serialize_with = "display")]
    pub cmd_diag2: f64,
    #[serde(serialize_with = "display")]
    pub cmd_diag3: f64,
    pub cycle: u64,
    pub cmd_cycle: u64,
    pub flags: u32,
    pub cmd_flags: u32,
    /// Estimator generation the applied command was computed from.
    pub cmd_generation: u32,
    pub est_flags: u32,
}

impl From<&PlantTruth> for TraceRow {
    fn from(t: &PlantTruth) -> TraceRow {
        TraceRow {
            t_s: t.t_s,
            ref_rad: t.ref_rad,
            theta_m_rad: t.theta_m_rad,
            theta_l_rad: t.theta_l_rad,
            omega_m_rad_s: t.omega_m_rad_s,
            tau_m_nm: t.tau_m_nm,
            tau_t_nm: t.tau_t_nm,
            tau_f_hat_nm: t.tau_f_hat_nm,
            tau_ext_nm: t.tau_ext_nm,
            tau_g_nm: t.tau_g_nm,
            tau_f_nm: t.tau_f_nm,
            tau_t_meas_nm: t.tau_t_meas_nm,
            omega_l_rad_s: t.omega_l_rad_s,
            e_v: t.e_v,
            cmd_diag0: t.cmd_diag[0],
            cmd_diag1: t.cmd_diag[1],
            cmd_diag2: t.cmd_diag[2],
            cmd_diag3: t.cmd_diag[3],
            cycle: t.header.cycle,
            cmd_cycle: t.cmd_cycle,
            flags: t.header.flags,
            cmd_flags: t.cmd_flags,
            cmd_generation: t.cmd_generation,
            est_flags: t.est_flags,
        }
    }
}

/// The header line of `trace.csv` (without the line end): [`TraceRow`]'s field names, as
/// serde sees them.
pub fn trace_header() -> String {
    let mut w = csv::WriterBuilder::new().has_headers(true).from_writer(Vec::new());
    let _ = w.serialize(TraceRow::default());
    let bytes = w.into_inner().unwrap_or_default();
    String::from_utf8_lossy(&bytes).lines().next().unwrap_or_default().to_string()
}

/// Writes `trace.csv`: the header at once (an empty run still has it), then one row per
/// [`TraceWriter::write`], through one reused csv writer and its buffer: a row costs no
/// allocation.
pub struct TraceWriter<W: Write> {
    w: crate::rowfmt::RowWriter<W>,
}

impl<W: Write> TraceWriter<W> {
    /// A writer over `inner` with a `capacity`-byte buffer; writes the header line.
    pub fn with_capacity(capacity: usize, mut inner: W) -> std::io::Result<Self> {
        writeln!(inner, "{}", trace_header())?;
        Ok(TraceWriter { w: crate::rowfmt::RowWriter::with_capacity(capacity, inner) })
    }

    pub fn new(inner: W) -> std::io::Result<Self> {
        Self::with_capacity(8 << 10, inner)
    }

    /// Appends one row (buffered).
    pub fn write(&mut self, row: &TraceRow) -> std::io::Result<()> {
        self.w.write_row(row)
    }

    /// Writes the buffer out and flushes `inner`.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }

    pub fn get_ref(&self) -> &W {
        self.w.get_ref()
    }

    /// Flushes and returns `inner`.
    pub fn into_inner(self) -> std::io::Result<W> {
        self.w.into_inner()
    }
}

/// Streams the rows of a `trace.csv` (columns matched by name from its header); a row that
/// does not parse is csv's error (its position says where).
pub fn trace_rows<R: std::io::Read>(r: R) -> impl Iterator<Item = Result<TraceRow, csv::Error>> {
    csv::ReaderBuilder::new().has_headers(true).from_reader(r).into_deserialize::<TraceRow>()
}

/// Why [`read_trace`] could not read a `trace.csv`.
#[derive(Debug)]
pub enum ReadTraceError {
    /// The file could not be opened.
    Open { path: std::path::PathBuf, error: std::io::Error },
    /// A row could not be read or does not have the columns' types.
    Row { path: std::path::PathBuf, error: csv::Error },
}

impl ReadTraceError {
    /// The file that failed.
    pub fn path(&self) -> &Path {
        match self {
            ReadTraceError::Open { path, .. } | ReadTraceError::Row { path, .. } => path,
        }
    }
}

impl std::fmt::Display for ReadTraceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReadTraceError::Open { path, error } => write!(f, "{}: {error}", path.display()),
            ReadTraceError::Row { path, error } => write!(f, "{}: {error}", path.display()),
        }
    }
}

impl std::error::Error for ReadTraceError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ReadTraceError::Open { error, .. } => Some(error),
            ReadTraceError::Row { error, .. } => Some(error),
        }
    }
}

/// For the callers that still report errors as text (`?` into a `String`).
impl From<ReadTraceError> for String {
    fn from(e: ReadTraceError) -> String {
        e.to_string()
    }
}

/// Reads `<run_dir>/trace.csv` (or the file `path` itself, if it is one) whole.
pub fn read_trace(path: &Path) -> Result<Vec<TraceRow>, ReadTraceError> {
    let file = if path.is_dir() { path.join("trace.csv") } else { path.to_path_buf() };
    let f = match std::fs::File::open(&file) {
        Ok(f) => f,
        Err(error) => return Err(ReadTraceError::Open { path: file, error }),
    };
    trace_rows(std::io::BufReader::new(f))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|error| ReadTraceError::Row { path: file, error })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The columns `trace.csv` always had, in order (the README lists them).
    const GOLDEN_HEADER: &str = "t_s,ref_rad,theta_m_rad,theta_l_rad,omega_m_rad_s,tau_m_nm,tau_t_nm,tau_f_hat_nm,tau_ext_nm,tau_g_nm,tau_f_nm,tau_t_meas_nm,omega_l_rad_s,e_v,cmd_diag0,cmd_diag1,cmd_diag2,cmd_diag3,cycle,cmd_cycle,flags,cmd_flags,cmd_generation,est_flags";

    /// The recorder's row before the typed schema: 24 `{}` fields, comma-separated.
    fn old_row(t: &PlantTruth) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            t.t_s,
            t.ref_rad,
            t.theta_m_rad,
            t.theta_l_rad,
            t.omega_m_rad_s,
            t.tau_m_nm,
            t.tau_t_nm,
            t.tau_f_hat_nm,
            t.tau_ext_nm,
            t.tau_g_nm,
            t.tau_f_nm,
            t.tau_t_meas_nm,
            t.omega_l_rad_s,
            t.e_v,
            t.cmd_diag[0],
            t.cmd_diag[1],
            t.cmd_diag[2],
            t.cmd_diag[3],
            t.header.cycle,
            t.cmd_cycle,
            t.header.flags,
            t.cmd_flags,
            t.cmd_generation,
            t.est_flags
        )
    }

    fn truths() -> Vec<PlantTruth> {
        let values = [
            0.0,
            -0.0,
            0.5,
            1.25,
            -3.0,
            1e-7,
            -2.5e-12,
            1e21,
            6.283185307179586,
            f64::MIN_POSITIVE,
            5e-324,
            f64::MAX,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            0.1 + 0.2,
        ];
        (0..values.len() as u64)
            .map(|k| {
                let v = |i: usize| values[(k as usize + i) % values.len()];
                let mut t = PlantTruth {
                    t_s: k as f64 * 5e-4,
                    ref_rad: v(0),
                    theta_m_rad: v(1),
                    theta_l_rad: v(2),
                    omega_m_rad_s: v(3),
                    tau_m_nm: v(4),
                    tau_t_nm: v(5),
                    tau_f_hat_nm: v(6),
                    tau_ext_nm: v(7),
                    tau_g_nm: v(8),
                    tau_f_nm: v(9),
                    tau_t_meas_nm: v(10),
                    omega_l_rad_s: v(11),
                    e_v: v(12),
                    cmd_diag: [v(13), v(14), v(15), v(0)],
                    cmd_cycle: k.saturating_sub(1),
                    cmd_flags: 0x11,
                    cmd_generation: 2,
                    est_flags: u32::MAX,
                    ..Default::default()
                };
                t.header.cycle = k + u64::MAX / 2;
                t.header.flags = 0x80000001;
                t
            })
            .collect()
    }

    #[test]
    fn the_header_is_the_columns_trace_csv_always_had() {
        assert_eq!(trace_header(), GOLDEN_HEADER);
    }

    #[test]
    fn rows_are_byte_identical_to_the_old_recorder_and_read_back_exactly() {
        let ts = truths();
        let mut w = TraceWriter::new(Vec::new()).unwrap();
        let mut want = format!("{GOLDEN_HEADER}\n");
        for t in &ts {
            w.write(&TraceRow::from(t)).unwrap();
            want.push_str(&old_row(t));
        }
        let bytes = w.into_inner().unwrap();
        assert_eq!(String::from_utf8(bytes.clone()).unwrap(), want);
        let back: Vec<TraceRow> = trace_rows(&bytes[..]).collect::<Result<_, _>>().unwrap();
        assert_eq!(back.len(), ts.len());
        for (r, t) in back.iter().zip(&ts) {
            let w = TraceRow::from(t);
            // bit for bit (NaN too)
            let bits = |r: &TraceRow| {
                [
                    r.t_s,
                    r.ref_rad,
                    r.theta_m_rad,
                    r.theta_l_rad,
                    r.omega_m_rad_s,
                    r.tau_m_nm,
                    r.tau_t_nm,
                    r.tau_f_hat_nm,
                    r.tau_ext_nm,
                    r.tau_g_nm,
                    r.tau_f_nm,
                    r.tau_t_meas_nm,
                    r.omega_l_rad_s,
                    r.e_v,
                    r.cmd_diag0,
                    r.cmd_diag1,
                    r.cmd_diag2,
                    r.cmd_diag3,
                ]
                .map(|x| if x.is_nan() { u64::MAX } else { x.to_bits() })
            };
            assert_eq!(bits(r), bits(&w));
            assert_eq!(
                (r.cycle, r.cmd_cycle, r.flags, r.cmd_flags, r.cmd_generation, r.est_flags),
                (w.cycle, w.cmd_cycle, w.flags, w.cmd_flags, w.cmd_generation, w.est_flags)
            );
        }
    }

    #[test]
    fn an_empty_trace_has_its_header_and_no_rows() {
        let bytes = TraceWriter::new(Vec::new()).unwrap().into_inner().unwrap();
        assert_eq!(String::from_utf8(bytes.clone()).unwrap(), format!("{GOLDEN_HEADER}\n"));
        assert_eq!(trace_rows(&bytes[..]).count(), 0);
    }

    /// The recorder reuses one writer: after the first row, a row allocates nothing.
    #[test]
    fn writing_a_row_does_not_allocate() {
        let ts = truths();
        let mut w = TraceWriter::with_capacity(1 << 20, std::io::sink()).unwrap();
        w.write(&TraceRow::from(&ts[0])).unwrap();
        let before = counting::thread_allocations();
        for _ in 0..50 {
            for t in &ts {
                w.write(&TraceRow::from(t)).unwrap();
            }
        }
        w.flush().unwrap();
        assert_eq!(counting::thread_allocations() - before, 0);
    }

    /// Test-binary allocator: the system's, counting each thread's allocations.
    mod counting {
        use std::alloc::{GlobalAlloc, Layout, System};
        use std::cell::Cell;

        thread_local! {
            static ALLOCS: Cell<u64> = const { Cell::new(0) };
        }

        pub fn thread_allocations() -> u64 {
            ALLOCS.with(|c| c.get())
        }

        struct Counting;

        // SAFETY: forwards to `System`; the counter is a const-initialised thread-local.
        unsafe impl GlobalAlloc for Counting {
            unsafe fn alloc(&self, l: Layout) -> *mut u8 {
                let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
                // SAFETY: as the caller's.
                unsafe { System.alloc(l) }
            }
            unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
                // SAFETY: as the caller's.
                unsafe { System.dealloc(p, l) }
            }
            unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
                let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
                // SAFETY: as the caller's.
                unsafe { System.realloc(p, l, n) }
            }
        }

        #[global_allocator]
        static A: Counting = Counting;
    }
}

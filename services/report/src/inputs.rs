//! `inputs.csv`: the estimator's inputs of each control cycle and the command that came out
//! of them, written beside `trace.csv` from the same plant truth sample (the recorder, the
//! in-process runner), for `backdrive replay`. Floats in `{}` Display (shortest round-trip):
//! read back, they are the same bits.

use crate::float::display;
use backdrive_types::PlantTruth;
use serde::{Deserialize, Serialize};
use std::io::Write;

/// One row of `inputs.csv`: cycle k's raw registers (what the sensor-reader converted for the
/// estimator), and the command the plant held in cycle k (`cmd_cycle`: the cycle of the
/// estimate it was computed from; the estimator consumed it as its applied command of the
/// next cycle), with the estimate's τ̂_f and fused joint torque it carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct InputRow {
    pub cycle: u64,
    pub motor_encoder_counts: i64,
    pub te_incremental_counts: i64,
    pub te_absolute_counts: i64,
    pub aux0_counts: i64,
    pub cmd_cycle: u64,
    pub cmd_flags: u32,
    pub cmd_generation: u32,
    /// The command as the actuator-writer wrote it (Nm; V).
    #[serde(serialize_with = "display")]
    pub cmd_tau_m_nm: f64,
    #[serde(serialize_with = "display")]
    pub cmd_e_v: f64,
    /// The estimate's friction τ̂_f and fused joint torque, as the command carried them (Nm).
    #[serde(serialize_with = "display")]
    pub tau_f_hat_nm: f64,
    #[serde(serialize_with = "display")]
    pub tau_t_meas_nm: f64,
    /// The plant's flags of the cycle (`MISSED`, `WATCHDOG`).
    pub flags: u32,
}

impl From<&PlantTruth> for InputRow {
    fn from(t: &PlantTruth) -> InputRow {
        InputRow {
            cycle: t.header.cycle,
            motor_encoder_counts: t.reg_motor_encoder_counts,
            te_incremental_counts: t.reg_te_incremental_counts,
            te_absolute_counts: t.reg_te_absolute_counts,
            aux0_counts: t.reg_aux0_counts,
            cmd_cycle: t.cmd_cycle,
            cmd_flags: t.cmd_flags,
            cmd_generation: t.cmd_generation,
            cmd_tau_m_nm: t.cmd_tau_m_nm,
            cmd_e_v: t.cmd_e_v,
            tau_f_hat_nm: t.tau_f_hat_nm,
            tau_t_meas_nm: t.tau_t_meas_nm,
            flags: t.header.flags,
        }
    }
}

/// Writes `inputs.csv` (header first), one [`InputRow`] per [`InputWriter::write`].
pub struct InputWriter<W: Write> {
    w: crate::rowfmt::RowWriter<W>,
    header: bool,
}

impl<W: Write> InputWriter<W> {
    pub fn with_capacity(capacity: usize, inner: W) -> Self {
        InputWriter { w: crate::rowfmt::RowWriter::with_capacity(capacity, inner), header: false }
    }

    /// Appends one row (the header first).
    pub fn write(&mut self, row: &InputRow) -> std::io::Result<()> {
        if !self.header {
            self.w.write_header(row)?;
            self.header = true;
        }
        self.w.write_row(row)
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }

    pub fn get_ref(&self) -> &W {
        self.w.get_ref()
    }
}

/// Reads every row of an `inputs.csv`.
pub fn read_inputs(path: &std::path::Path) -> Result<Vec<InputRow>, String> {
    // A regular file only (a FIFO would block the reader).
    let f = backdrive_config::open_regular(path).map_err(|e| format!("{}: {e}", path.display()))?;
    csv::ReaderBuilder::new()
        .has_headers(true)
        .from_reader(std::io::BufReader::new(f))
        .into_deserialize::<InputRow>()
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_read_back_bit_for_bit() {
        let mut t = PlantTruth {
            reg_motor_encoder_counts: -7,
            cmd_tau_m_nm: 0.1 + 0.2,
            tau_f_hat_nm: -1e-9,
            ..Default::default()
        };
        t.header.cycle = 3;
        let mut w = InputWriter::with_capacity(256, Vec::new());
        w.write(&InputRow::from(&t)).unwrap();
        w.flush().unwrap();
        let bytes = w.w.into_inner().unwrap();
        let dir = std::env::temp_dir().join(format!("inputs-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("inputs.csv"), &bytes).unwrap();
        let rows = read_inputs(&dir.join("inputs.csv")).unwrap();
        assert_eq!(rows, vec![InputRow::from(&t)]);
        assert_eq!(rows[0].cmd_tau_m_nm.to_bits(), (0.1f64 + 0.2).to_bits());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

//! The in-process runner's row writer: `trace.csv` and `inputs.csv` formatted and written on a
//! thread of their own, so that the loop's thread runs the plant and the stages while the other
//! core formats the floats (about half of a cycle's time when both ran on one thread).
//!
//! The rows go over in batches in cycle order, through a bounded channel: the files are the
//! same bytes as when written inline, and the loop can run at most [`IN_FLIGHT`] batches ahead
//! of the writer. The batches are recycled, so the steady state allocates nothing.

use backdrive_report::{InputRow, InputWriter, TraceRow, TraceWriter};
use std::fs::File;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

/// Rows per batch.
pub const BATCH_ROWS: usize = 4096;
/// Batches queued between the loop and the writer.
pub const IN_FLIGHT: usize = 4;

#[derive(Default)]
struct Batch {
    trace: Vec<TraceRow>,
    inputs: Vec<InputRow>,
}

impl Batch {
    fn with_capacity() -> Self {
        Batch { trace: Vec::with_capacity(BATCH_ROWS), inputs: Vec::with_capacity(BATCH_ROWS) }
    }
}

/// Which file failed, and how.
#[derive(Debug)]
pub enum RowError {
    Trace(std::io::Error),
    Inputs(std::io::Error),
}

/// The loop's end of the row writer.
pub struct RowThread {
    cur: Batch,
    tx: Option<SyncSender<Batch>>,
    back: Receiver<Batch>,
    handle: Option<JoinHandle<Result<(), RowError>>>,
}

impl RowThread {
    /// Starts the writer over the two (already created) writers.
    pub fn spawn(mut trace: TraceWriter<File>, mut inputs: InputWriter<File>) -> std::io::Result<Self> {
        let (tx, rx) = sync_channel::<Batch>(IN_FLIGHT);
        let (back_tx, back) = sync_channel::<Batch>(IN_FLIGHT + 2);
        let handle = std::thread::Builder::new().name("rows".into()).spawn(move || {
            for mut b in rx {
                for r in &b.trace {
                    trace.write(r).map_err(RowError::Trace)?;
                }
                for r in &b.inputs {
                    inputs.write(r).map_err(RowError::Inputs)?;
                }
                b.trace.clear();
                b.inputs.clear();
                let _ = back_tx.try_send(b);
            }
            trace.flush().map_err(RowError::Trace)?;
            inputs.flush().map_err(RowError::Inputs)
        })?;
        Ok(RowThread { cur: Batch::with_capacity(), tx: Some(tx), back, handle: Some(handle) })
    }

    /// Queues cycle k's rows. Err: the writer stopped (its error comes from [`Self::finish`]).
    pub fn push(&mut self, trace: TraceRow, inputs: InputRow) -> Result<(), ()> {
        self.cur.trace.push(trace);
        self.cur.inputs.push(inputs);
        if self.cur.trace.len() >= BATCH_ROWS {
            let next = self.back.try_recv().unwrap_or_else(|_| Batch::with_capacity());
            let full = std::mem::replace(&mut self.cur, next);
            self.tx.as_ref().ok_or(())?.send(full).map_err(|_| ())?;
        }
        Ok(())
    }

    /// Sends the last rows, waits for the writer and returns its result.
    pub fn finish(mut self) -> Result<(), RowError> {
        let last = std::mem::take(&mut self.cur);
        if let Some(tx) = self.tx.take() {
            let _ = tx.send(last);
        }
        match self.handle.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(RowError::Trace(std::io::Error::other("the row writer panicked"))),
            None => Ok(()),
        }
    }
}

impl Drop for RowThread {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

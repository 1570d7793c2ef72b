//! What `sim-plant run` does after each of the node's inputs ([`Shell`]): hand the node
//! the driver's queue overflow, end the run on the node's error or on a sample or truth
//! put zenoh refused (a refused status put is only a warning), print the node's notices
//! and write its trace rows.

use std::fs::File;
use std::io::BufWriter;
use std::sync::{Arc, Mutex, PoisonError};

use anyhow::anyhow;
use protocol::node::{Node, PublicationId};
use sim_plant::{PlantNode, TraceWriter};
use zenoh_driver::runner::{HookError, RunReport};

/// The trace file's writer, shared by the shell (rows as they come) and `run` (the flush
/// at the end).
pub(crate) type Trace = TraceWriter<BufWriter<File>>;

/// What the process does after each of the node's inputs (module documentation).
pub(crate) struct Shell {
    trace: Arc<Mutex<Option<Trace>>>,
    /// Every publication's key, for errors.
    keys: Vec<String>,
    status: PublicationId,
    status_failures_seen: u64,
}

impl Shell {
    pub(crate) fn new(node: &PlantNode, trace: Arc<Mutex<Option<Trace>>>) -> Self {
        Self {
            trace,
            keys: node
                .declarations()
                .publications
                .into_iter()
                .map(|p| p.key)
                .collect(),
            status: node.publications().status,
            status_failures_seen: 0,
        }
    }

    pub(crate) fn after_input(
        &mut self,
        node: &mut PlantNode,
        report: &RunReport,
    ) -> Result<(), HookError> {
        node.set_queue_overflow(report.counters.queue_full);
        if let Some(error) = node.take_error() {
            return Err(Box::new(error));
        }
        for (index, &failed) in report.failed_puts.iter().enumerate() {
            let key = self.keys.get(index).map_or("?", String::as_str);
            if PublicationId(index) == self.status {
                // A status a monitor misses is only worth a warning.
                if failed > self.status_failures_seen {
                    self.status_failures_seen = failed;
                    eprintln!("sim-plant: warning: zenoh refused the status put on {key}");
                }
            } else if failed > 0 {
                return Err(anyhow!("zenoh refused a put on {key}").into());
            }
        }
        for notice in node.drain_notices() {
            let level = if notice.is_warning() { "warning: " } else { "" };
            eprintln!("sim-plant: {level}{notice}");
        }
        let mut trace = self.trace.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(trace) = trace.as_mut()
            && let Some(rows) = node.take_trace_rows()
        {
            for row in rows {
                trace
                    .write_row(&row)
                    .map_err(|e| anyhow!("writing the trace: {e}"))?;
            }
        }
        Ok(())
    }
}

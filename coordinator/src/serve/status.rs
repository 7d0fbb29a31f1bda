//! `kugel status`: the progress report.

use std::sync::Arc;

use anyhow::Result;
use kugel_protocol::{
    expect_frame, worker_msg_name, Connection, CoordMsg, ProtocolError, StatusReport, WorkerMsg, WorkerStatus,
};
use tokio::net::TcpStream;

use super::Shared;

pub(super) async fn status_session(shared: &Arc<Shared>, conn: &mut Connection<TcpStream>) -> Result<()> {
    let q: WorkerMsg = expect_frame(conn, "StatusQuery", shared.timing.handshake).await?;
    if q != WorkerMsg::StatusQuery {
        return Err(ProtocolError::Unexpected {
            got: worker_msg_name(&q).into(),
            expected: "StatusQuery",
        }
        .into());
    }
    let report = status_report(shared);
    conn.send(&CoordMsg::Status(report)).await?;
    Ok(())
}

pub(super) fn status_report(shared: &Shared) -> StatusReport {
    let st = shared.lock();
    let total = st.sched.tile_count() as u32;
    let done = st.sched.done_count() as u32;
    // This job's rate in this run: tiles committed since the first one was, so time
    // spent waiting for workers (or tiles restored from a journal) does not count.
    let rate = match st.first_commit {
        Some(t0) if st.committed > 1 => (st.committed - 1) as f64 / t0.elapsed().as_secs_f64().max(1e-3),
        _ => 0.0,
    };
    StatusReport {
        job_id: shared.info.job_id,
        tiles_total: total,
        tiles_done: done,
        tiles_leased: st.sched.leased_count() as u32,
        tiles_per_second: rate,
        eta_seconds: (rate > 0.0).then(|| total.saturating_sub(done) as f64 / rate),
        workers: st
            .peers
            .iter()
            .map(|(&id, p)| WorkerStatus {
                id,
                name: p.name.clone(),
                address: p.address.to_string(),
                threads: p.threads,
                connected: p.connected,
                tiles_submitted: p.submitted,
                scene_bytes_fetched: p.fetched,
                excluded: p.excluded,
            })
            .collect(),
    }
}

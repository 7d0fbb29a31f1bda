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
    let secs = shared.started.elapsed().as_secs_f64().max(1e-3);
    let rate = st.committed as f64 / secs;
    StatusReport {
        job_id: shared.info.job_id,
        tiles_total: total,
        tiles_done: done,
        tiles_leased: st.sched.leased_count() as u32,
        tiles_per_second: rate,
        eta_seconds: (rate > 0.0).then(|| (total - done) as f64 / rate),
        workers: st
            .peers
            .iter()
            .map(|(&id, p)| WorkerStatus {
                id,
                name: p.name.clone(),
                address: p.address.clone(),
                threads: p.threads,
                connected: p.connected,
                tiles_submitted: p.submitted,
                excluded: p.excluded,
            })
            .collect(),
    }
}

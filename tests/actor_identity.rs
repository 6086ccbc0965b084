//! Multi-process: actor identity on the `replay` binary's insert streams (issue 36 item 3). An
//! insert stream leases the actor id of its first transition: a second live stream claiming
//! it is refused (ALREADY_EXISTS, naming the id), a stream that carries another actor's
//! transition is ended (PERMISSION_DENIED) before any of that request is stored, both are
//! counted by reason, the lease holder keeps inserting, and a closed stream's id is free again.

mod support;

use proto::v1 as pb;
use support::{
    insert_request as request, replay_client, run_bounded, synthetic_transitions as transitions,
    ReplayProcess, PATIENCE,
};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use types::wire;

type Client = pb::replay_client::ReplayClient<Channel>;

/// An insert stream kept open: requests go in one at a time, each answered before the next.
struct OpenInsert {
    requests: mpsc::Sender<pb::InsertRequest>,
    responses: tonic::Streaming<pb::InsertResponse>,
}

impl OpenInsert {
    async fn open(client: &mut Client) -> Self {
        let (requests, rx) = mpsc::channel(4);
        let responses = client
            .insert(ReceiverStream::new(rx))
            .await
            .expect("insert stream")
            .into_inner();
        Self {
            requests,
            responses,
        }
    }

    /// Sends `req` and returns its response, or the status the stream ended with.
    async fn send(&mut self, req: pb::InsertRequest) -> Result<pb::InsertResponse, tonic::Status> {
        self.requests.send(req).await.expect("stream open");
        match self.responses.message().await? {
            Some(r) => Ok(r),
            None => Err(tonic::Status::unknown("stream ended without a status")),
        }
    }
}

async fn stats(client: &mut Client) -> pb::ReplayStats {
    client
        .info(pb::InfoRequest {})
        .await
        .expect("info")
        .into_inner()
}

#[test]
fn an_actor_id_belongs_to_one_live_insert_stream() {
    let service = ReplayProcess::start("actor_identity", 4);
    let endpoint = service.endpoint();
    run_bounded(2 * PATIENCE, async move {
        let mut client = replay_client(endpoint.clone()).await;
        let own = transitions(5, 1, 30);
        let mut holder = OpenInsert::open(&mut client).await;
        let ack = holder.send(request(0, &own[..10])).await.unwrap();
        assert!(ack.rejections.is_empty(), "{ack:?}");
        assert_eq!(stats(&mut client).await.size, 10);

        // A second stream claiming actor 5 while the first is live: refused, naming the id.
        let mut impostor = OpenInsert::open(&mut replay_client(endpoint.clone()).await).await;
        let forged = transitions(5, 99, 10);
        let status = impostor.send(request(0, &forged)).await.unwrap_err();
        assert_eq!(status.code(), tonic::Code::AlreadyExists, "{status:?}");
        assert!(
            status.message().contains("actor id 5"),
            "{}",
            status.message()
        );

        // A stream of actor 6 that slips in a transition of actor 5: ended before storing.
        let mut other = OpenInsert::open(&mut replay_client(endpoint.clone()).await).await;
        let six = transitions(6, 2, 10);
        assert!(other
            .send(request(0, &six[..5]))
            .await
            .unwrap()
            .rejections
            .is_empty());
        let mut mixed = request(1, &six[5..]);
        mixed
            .transitions
            .push(wire::encode_transition(&forged[0], false));
        let status = other.send(mixed).await.unwrap_err();
        assert_eq!(status.code(), tonic::Code::PermissionDenied, "{status:?}");
        assert!(
            status.message().contains("claims actor id 5")
                && status.message().contains("holds actor id 6"),
            "{}",
            status.message()
        );

        let s = stats(&mut client).await;
        assert_eq!(s.size, 15, "only the holders' transitions are stored");
        assert_eq!(s.rejected_by_reason.get("ACTOR_ID_HELD"), Some(&1), "{s:?}");
        assert_eq!(s.rejected_by_reason.get("FOREIGN_ACTOR"), Some(&1), "{s:?}");

        // The holder goes on; once it closes, the id is free for a new stream.
        let ack = holder.send(request(1, &own[10..20])).await.unwrap();
        assert!(ack.rejections.is_empty(), "{ack:?}");
        drop(holder);
        let mut next = None;
        let deadline = tokio::time::Instant::now() + PATIENCE;
        while next.is_none() {
            let mut again = OpenInsert::open(&mut replay_client(endpoint.clone()).await).await;
            match again.send(request(2, &own[20..])).await {
                Ok(ack) => next = Some(ack),
                // The service may not have seen the old stream end yet (a hang guard only).
                Err(s) if s.code() == tonic::Code::AlreadyExists => {
                    assert!(tokio::time::Instant::now() < deadline, "lease never freed");
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                }
                Err(s) => panic!("{s:?}"),
            }
        }
        assert!(next.unwrap().rejections.is_empty());
        assert_eq!(stats(&mut client).await.size, 35, "actor 5: 30, actor 6: 5");
    });
}

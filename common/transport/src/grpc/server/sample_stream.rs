//! `Replay.SampleStream`, the learner's bulk path over gRPC: a thread per stream cuts a batch
//! for each credit the client grants (so batches waiting in HTTP/2 windows and queues never
//! count as sampled by the rate limiter); [`SampleStreamRoute`] serves them through
//! [`ReplyCodec`], which encodes each reply from the stored frames straight into tonic's
//! buffer (no `pb::Frame` copies, the bytes prost would write). The generated server
//! handles every other method of the service.

use std::convert::Infallible;
use std::sync::{Arc, Condvar, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use crate::grpc::batch_codec::{BatchReply, ReplyCodec, SAMPLE_STREAM_PATH};
use proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::codegen::{http, Body, BoxFuture, Service, StdError};
use tonic::server::{NamedService, StreamingService};
use tonic::{Request, Response, Status, Streaming};

use crate::backend::{ReplayBackend, SampleError, MAX_BATCH};

/// How long the stream's thread waits for a credit or a batch before checking that its peer is
/// still there.
const CUT_WAIT: Duration = Duration::from_millis(200);

/// The batches a client has asked for and not yet been sent; `open` is false once its request
/// side has ended.
struct Credits {
    state: Mutex<(u64, bool)>,
    changed: Condvar,
}

enum Credit {
    Taken,
    Waiting,
    Ended,
}

impl Credits {
    fn new(first: u32) -> Self {
        Self {
            state: Mutex::new((u64::from(first.max(1)), true)),
            changed: Condvar::new(),
        }
    }

    fn update(&self, f: impl FnOnce(&mut (u64, bool))) {
        f(&mut self.state.lock().expect("credits lock"));
        self.changed.notify_all();
    }

    /// One credit, waiting up to `wait` for it.
    fn take(&self, wait: Duration) -> Credit {
        let state = self.state.lock().expect("credits lock");
        let (mut state, _) = self
            .changed
            .wait_timeout_while(state, wait, |(n, open)| *n == 0 && *open)
            .expect("credits lock");
        match *state {
            (0, true) => Credit::Waiting,
            (0, false) => Credit::Ended,
            (ref mut n, _) => {
                *n -= 1;
                Credit::Taken
            }
        }
    }
}

/// Opens one stream: its first request names the batch size, the frame cache and the first
/// credits; a task adds later requests' credits; a thread cuts batches of `batch_size` against
/// them until the peer goes, its credits run out after its request side ended, or the service
/// shuts down (then the stream ends with the error).
pub async fn open<S>(
    backend: Arc<dyn ReplayBackend>,
    mut requests: S,
) -> Result<ReceiverStream<Result<BatchReply, Status>>, Status>
where
    S: Stream<Item = Result<pb::SampleRequest, Status>> + Send + Unpin + 'static,
{
    let r = match requests.next().await {
        Some(first) => first?,
        None => return Err(Status::invalid_argument("SampleStream: no request")),
    };
    let n = r.batch_size as usize;
    let frame_cache_bytes = crate::grpc::batch_codec::frame_cache_bytes(&r);
    if n == 0 || n > MAX_BATCH {
        return Err(Status::invalid_argument(format!(
            "batch_size {n} must be in [1, {MAX_BATCH}]"
        )));
    }
    let credits = Arc::new(Credits::new(r.credits));
    let granted = credits.clone();
    tokio::spawn(async move {
        while let Some(Ok(more)) = requests.next().await {
            granted.update(|(n, _)| *n = n.saturating_add(u64::from(more.credits)));
        }
        granted.update(|(_, open)| *open = false);
    });
    // Credits bound what runs ahead; the channel only hands batches to tonic.
    let (tx, rx) = mpsc::channel(2);
    std::thread::Builder::new()
        .name("sample-stream".into())
        .spawn(move || loop {
            match credits.take(CUT_WAIT) {
                Credit::Taken => {}
                Credit::Waiting if !tx.is_closed() => continue,
                Credit::Waiting | Credit::Ended => return,
            }
            let reply = loop {
                match backend.sample(n, Some(CUT_WAIT)) {
                    Ok(cut) => {
                        break Ok(BatchReply {
                            request_id: r.request_id,
                            items: cut.items,
                            rate_limiter: cut.rate_limiter,
                            frame_cache_bytes,
                        })
                    }
                    Err(SampleError::Timeout(..)) if !tx.is_closed() => continue,
                    Err(SampleError::Timeout(..)) => return,
                    Err(e) => break Err(sample_status(e)),
                }
            };
            let failed = reply.is_err();
            if tx.blocking_send(reply).is_err() || failed {
                return;
            }
        })
        .map_err(|e| Status::internal(e.to_string()))?;
    Ok(ReceiverStream::new(rx))
}

/// The replay service with `SampleStream` served through [`ReplyCodec`].
#[derive(Clone)]
pub struct SampleStreamRoute<S> {
    inner: S,
    backend: Arc<dyn ReplayBackend>,
    max_message_bytes: usize,
}

impl<S> SampleStreamRoute<S> {
    pub fn new(inner: S, backend: Arc<dyn ReplayBackend>, max_message_bytes: usize) -> Self {
        Self {
            inner,
            backend,
            max_message_bytes,
        }
    }
}

impl<S: NamedService> NamedService for SampleStreamRoute<S> {
    const NAME: &'static str = S::NAME;
}

struct Batches(Arc<dyn ReplayBackend>);

impl StreamingService<pb::SampleRequest> for Batches {
    type Response = BatchReply;
    type ResponseStream = ReceiverStream<Result<BatchReply, Status>>;
    type Future = BoxFuture<Response<Self::ResponseStream>, Status>;

    fn call(&mut self, request: Request<Streaming<pb::SampleRequest>>) -> Self::Future {
        let backend = self.0.clone();
        Box::pin(async move { open(backend, request.into_inner()).await.map(Response::new) })
    }
}

impl<S, B> Service<http::Request<B>> for SampleStreamRoute<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>, Error = Infallible>,
    S::Future: Send + 'static,
    B: Body + Send + 'static,
    B::Error: Into<StdError> + Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if req.uri().path() != SAMPLE_STREAM_PATH {
            return Box::pin(self.inner.call(req));
        }
        let (backend, max) = (self.backend.clone(), self.max_message_bytes);
        Box::pin(async move {
            let mut grpc = tonic::server::Grpc::new(ReplyCodec)
                .apply_max_message_size_config(Some(max), Some(max));
            Ok(grpc.streaming(Batches(backend), req).await)
        })
    }
}

/// The gRPC status of a sample that could not be served.
pub(super) fn sample_status(e: SampleError) -> Status {
    match e {
        SampleError::Timeout(..) => Status::deadline_exceeded(e.to_string()),
        SampleError::BadSize(..) => Status::invalid_argument(e.to_string()),
        SampleError::Shutdown => Status::unavailable(e.to_string()),
    }
}

//! The learner's ends: the batch source (polling thread) and the weights publisher.

use super::*;

type BatchResult = Result<Vec<Transition>, String>;

/// The learner's batch source: a polling thread keeps `depth` batches requested or decoded
/// ahead of the learner, so `sample` pops a ready batch. The queue to the learner is never
/// full, so taking a batch wakes no thread (a woken decoder would preempt the learner on its
/// core and run its decode inside `sample`).
pub struct ShmBatchSource {
    rx: std_mpsc::Receiver<BatchResult>,
    ahead: Ahead,
    batch_size: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// The learner's stop flag ([`BatchSource::set_stop`]).
    learner_stop: Option<Arc<AtomicBool>>,
}

impl ShmBatchSource {
    pub fn connect(opts: &ShmOptions, depth: usize) -> Result<Self> {
        let (tx, rx) = std_mpsc::channel();
        let (ready_tx, ready_rx) = std_mpsc::channel();
        let ahead = Ahead::default();
        let batch_size = Arc::new(AtomicUsize::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (o, ah, bs, st) = (
            opts.clone(),
            ahead.clone(),
            batch_size.clone(),
            stop.clone(),
        );
        let thread = std::thread::Builder::new()
            .name("shm-batches".into())
            .spawn(move || {
                let ends = LoopEnds {
                    ahead: &ah,
                    batch_size: &bs,
                    stop: &st,
                    tx: &tx,
                };
                if let Err(e) = batch_loop(&o, depth.max(1), ends, &ready_tx) {
                    let _ = ready_tx.send(Err(e.to_string()));
                    let _ = tx.send(Err(e.to_string()));
                }
            })?;
        match ready_rx.recv_timeout(opts.timeout + Duration::from_secs(1)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => anyhow::bail!(e),
            Err(_) => anyhow::bail!("iceoryx2 batch source did not connect"),
        }
        Ok(Self {
            rx,
            ahead,
            batch_size,
            stop,
            thread: Some(thread),
            learner_stop: None,
        })
    }
}

/// What the polling thread shares with its `ShmBatchSource`.
struct LoopEnds<'a> {
    ahead: &'a Ahead,
    batch_size: &'a AtomicUsize,
    stop: &'a AtomicBool,
    tx: &'a std_mpsc::Sender<BatchResult>,
}

fn batch_loop(
    o: &ShmOptions,
    depth: usize,
    ends: LoopEnds,
    ready: &std_mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let LoopEnds {
        ahead,
        batch_size,
        stop,
        tx,
    } = ends;
    let node = node("learner-batches")?;
    let rf = open(&node, &o.run_id, Topic::SampleRequests, o.max_actors)?;
    let bf = open(&node, &o.run_id, Topic::Batches, o.max_actors)?;
    let requests = publisher(&rf, o.seal(Topic::SampleRequests), 64, o.timeout)?;
    let mut batches = subscriber(&bf, o.seal(Topic::Batches))?;
    wait_until(o.timeout, "the replay service's sample subscriber", || {
        rf.dynamic_config().number_of_subscribers() > 0
    })?;
    let _ = ready.send(Ok(()));
    // Request ids: this client's tag in the upper half, a counter in the lower.
    let tag =
        (std::process::id() as u64) << 32 ^ (Instant::now().elapsed().subsec_nanos() as u64) << 48;
    let mut next_id = 0u64;
    let mut outstanding: Vec<(u64, usize)> = Vec::new();
    let mut current = 0usize;
    while !stop.load(Ordering::Relaxed) {
        let want = batch_size.load(Ordering::Acquire);
        if want != current {
            current = want;
        }
        let mut idle = true;
        while current > 0 && ahead.count() < depth {
            ahead.add();
            next_id += 1;
            let id = tag | (next_id & 0xFFFF_FFFF);
            publish_delivered(
                &requests,
                &pb::SampleRequest {
                    batch_size: current as u32,
                    timeout_ms: 0,
                    request_id: id,
                    frame_cache_mib: 0,
                    ..Default::default()
                },
                o.timeout,
            )?;
            outstanding.push((id, current));
        }
        // Straight from shared memory into frames (no copy of the message in between).
        while let Some(decoded) = batches.with_next(wire::decode_sample_response)? {
            let Ok(decoded) = decoded else {
                continue; // not sealed with the run's secret: dropped and counted
            };
            let (request_id, result) = decoded.context("decode batch")?;
            let Some(pos) = outstanding.iter().position(|(id, _)| *id == request_id) else {
                continue;
            };
            let (_, size) = outstanding.swap_remove(pos);
            idle = false;
            if size != current {
                ahead.taken();
                continue;
            }
            if tx.send(result).is_err() {
                return Ok(());
            }
        }
        if idle {
            std::thread::sleep(Duration::from_micros(50));
        }
    }
    Ok(())
}

impl BatchSource for ShmBatchSource {
    fn sample(&mut self, batch_size: usize) -> Result<Vec<Transition>> {
        self.batch_size.store(batch_size, Ordering::Release);
        loop {
            let batch = match self.rx.recv_timeout(crate::STOP_POLL) {
                Ok(batch) => batch,
                Err(std_mpsc::RecvTimeoutError::Timeout) => {
                    if crate::stopping(&self.learner_stop) {
                        return Err(crate::Stopped.into());
                    }
                    continue;
                }
                Err(std_mpsc::RecvTimeoutError::Disconnected) => {
                    anyhow::bail!("iceoryx2 batch thread ended")
                }
            };
            self.ahead.taken();
            let batch = batch.map_err(|e| anyhow!(e))?;
            if batch.len() == batch_size {
                return Ok(batch);
            }
        }
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.learner_stop = Some(stop);
    }
}

impl Drop for ShmBatchSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The learner's weights publisher: a thread owns the port and keeps its connections
/// fresh, so subscribers that join late receive the latest weights (history 1).
pub struct ShmWeightsPublisher {
    tx: Option<std_mpsc::Sender<pb::PolicyWeights>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl ShmWeightsPublisher {
    pub fn connect(opts: &ShmOptions) -> Result<Self> {
        let (tx, rx) = std_mpsc::channel::<pb::PolicyWeights>();
        let o = opts.clone();
        let thread = std::thread::Builder::new()
            .name("shm-weights".into())
            .spawn(move || -> Result<()> {
                let node = node("learner-weights")?;
                let wf = open(&node, &o.run_id, Topic::Weights, o.max_actors)?;
                let mut publisher_port: Option<Sender> = None;
                loop {
                    match rx.recv_timeout(Duration::from_millis(10)) {
                        Ok(w) => {
                            let p = match publisher_port.take() {
                                Some(p) => p,
                                None => publisher(
                                    &wf,
                                    o.seal(Topic::Weights),
                                    w.encoded_len(),
                                    o.timeout,
                                )?,
                            };
                            publish(&p, &w)?;
                            publisher_port = Some(p);
                        }
                        Err(std_mpsc::RecvTimeoutError::Timeout) => {}
                        Err(std_mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
                    }
                    if let Some(p) = &publisher_port {
                        use iceoryx2::port::update_connections::UpdateConnections;
                        let _ = p.port().update_connections();
                    }
                }
            })?;
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
        })
    }
}

impl WeightsPublisher for ShmWeightsPublisher {
    fn publish(&mut self, weights: &PolicyWeights) -> Result<()> {
        let tx = self.tx.as_ref().context("publisher closed")?;
        if tx.send(wire::weights_to_proto(weights)).is_err() {
            let err = self.thread.take().map(|t| t.join());
            anyhow::bail!("weights thread ended: {err:?}");
        }
        Ok(())
    }
}

impl Drop for ShmWeightsPublisher {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

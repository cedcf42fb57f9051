//! iceoryx2 wiring shared by every process: node, topics (pub/sub + event service of the same
//! name), and the two QoS profiles the pipeline uses.
//!
//! All ports are created before the real-time loop. In the loop a publish is
//! `loan_uninit → write_payload → send` (one TLSF allocation inside iceoryx2) plus `notify()`,
//! and a receive drains the queue keeping the newest sample (allocation-free).

use crate::sem_service::SemService;
use backdrive_config::EventTransport;
use backdrive_types::{
    Command, CycleHeader, Estimate, EstimatorSnapshot, PlantTruth, SensorRegisters, SnapshotRequest, SwapControl,
    SwapStatus,
};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError};
use std::fmt;
use std::time::Duration;

/// Access to the [`CycleHeader`] every sample starts with.
pub trait Sample: Copy + fmt::Debug + Default + ZeroCopySend + 'static {
    const TYPE_NAME: &'static str;
    fn header(&self) -> &CycleHeader;
    fn header_mut(&mut self) -> &mut CycleHeader;
}

macro_rules! impl_sample {
    ($($t:ty),*) => {$(
        impl Sample for $t {
            const TYPE_NAME: &'static str = <$t>::TYPE_NAME;
            #[inline] fn header(&self) -> &CycleHeader { &self.header }
            #[inline] fn header_mut(&mut self) -> &mut CycleHeader { &mut self.header }
        }
    )*};
}
impl_sample!(
    SensorRegisters,
    Estimate,
    Command,
    PlantTruth,
    SnapshotRequest,
    EstimatorSnapshot,
    SwapControl,
    SwapStatus
);

/// A failure to set up IPC (start-up only), by what failed; iceoryx2's own error is kept
/// where the caller may act on it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IpcError {
    /// The topic's service exists with another sample layout than this build's (`type_name`
    /// carries the layout hash): the processes come from different builds.
    IncompatibleLayout { topic: String, type_name: &'static str },
    /// The topic's service exists with other QoS settings (buffer, history, publishers…).
    QosMismatch { topic: String, cause: PublishSubscribeOpenError },
    /// Opening or creating the topic's service kept failing (a racing creator or cleanup)
    /// for the start-up retry window; the last error.
    Unavailable { topic: String, last: Option<PublishSubscribeOpenOrCreateError> },
    /// Any other set-up step (names, the iceoryx2 config, node, ports, events, blackboards),
    /// with iceoryx2's error text.
    Setup { what: String, detail: String },
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IpcError::IncompatibleLayout { topic, type_name } => write!(
                f,
                "topic {topic}: the service exists with a different sample layout than this build's `{type_name}`: \
                 the processes come from different builds; rebuild all of them (cargo build --release) and restart \
                 the pipeline"
            ),
            IpcError::QosMismatch { topic, cause } => write!(f, "topic {topic} (QoS mismatch): {cause:?}"),
            IpcError::Unavailable { topic, last } => write!(f, "topic {topic}: {last:?}"),
            IpcError::Setup { what, detail } => write!(f, "{what}: {detail}"),
        }
    }
}
impl std::error::Error for IpcError {}

fn ipc_err(what: impl Into<String>, detail: impl fmt::Debug) -> IpcError {
    IpcError::Setup { what: what.into(), detail: format!("{detail:?}") }
}

/// What a failed `open_or_create` of a topic's service means for the caller.
fn classify_open_or_create(
    topic: &str,
    type_name: &'static str,
    e: PublishSubscribeOpenOrCreateError,
) -> Option<IpcError> {
    use PublishSubscribeOpenError as O;
    let PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(o) = e else { return None };
    match o {
        O::IncompatibleTypes => Some(IpcError::IncompatibleLayout { topic: topic.into(), type_name }),
        O::IncompatibleMessagingPattern
        | O::IncompatibleAttributes
        | O::IncompatibleOverflowBehavior
        | O::DoesNotSupportRequestedMinBufferSize
        | O::DoesNotSupportRequestedMinHistorySize
        | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
        | O::DoesNotSupportRequestedAmountOfPublishers
        | O::DoesNotSupportRequestedAmountOfSubscribers
        | O::DoesNotSupportRequestedAmountOfNodes => Some(IpcError::QosMismatch { topic: topic.into(), cause: o }),
        _ => None, // transient (being created or cleaned up): retried
    }
}

/// Queueing behaviour of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// Control data: latest value wins, the producer never blocks (safe overflow), history 1
    /// for late joiners, queue [`CONTROL_DEPTH`], two publishers for a make-before-break
    /// hand-over.
    Control,
    /// Lossless trace to a non-RT consumer: a deep queue without overflow. The publisher
    /// discards when the queue is full in real time (counted), and waits in sim (lossless).
    Trace { depth: usize, block_when_full: bool },
}

/// The process's iceoryx2 nodes: the IPC node for all data and the socket events, and (with
/// the semaphore transport) a node of [`SemService`] for the control topics' events.
pub struct Ipc {
    node: Node<ipc::Service>,
    sem: Option<Node<SemService>>,
}

impl Ipc {
    /// Loads the run's iceoryx2 config (its own prefix and root path) and creates the node
    /// with it. Signal handling is ours (`SignalHandlingMode::Disabled`).
    pub fn new(node_name: &str, iceoryx2_toml: &std::path::Path) -> Result<Ipc, IpcError> {
        Self::with_transport(node_name, iceoryx2_toml, EventTransport::Socket)
    }

    /// As [`Ipc::new`], with the control topics' events on `transport` (every process of a run
    /// must use the same one: the launcher's config says which).
    pub fn with_transport(
        node_name: &str,
        iceoryx2_toml: &std::path::Path,
        transport: EventTransport,
    ) -> Result<Ipc, IpcError> {
        let cfg = load_config(iceoryx2_toml)?;
        let node = create_node::<ipc::Service>(node_name, &cfg)?;
        let sem = match transport {
            EventTransport::Socket => None,
            EventTransport::Semaphore => Some(create_node::<SemService>(node_name, &cfg)?),
        };
        Ok(Ipc { node, sem })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    fn pubsub<T: Sample>(
        &self,
        topic: &str,
        qos: Qos,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>, IpcError> {
        let name: ServiceName = topic.try_into().map_err(|e| ipc_err(topic, e))?;
        // open_or_create can race a concurrent creator or a cleanup; retry briefly (start-up only).
        let mut last = None;
        for _ in 0..200 {
            let b = self.node.service_builder(&name).publish_subscribe::<T>();
            let b = match qos {
                Qos::Control => b
                    .history_size(1)
                    .subscriber_max_buffer_size(CONTROL_DEPTH.max(RECORDER_TAP_DEPTH))
                    .subscriber_max_borrowed_samples(1)
                    .enable_safe_overflow(true)
                    .max_publishers(2)
                    .max_subscribers(4)
                    .max_nodes(8),
                Qos::Trace { depth, .. } => b
                    .history_size(0)
                    .subscriber_max_buffer_size(depth)
                    .subscriber_max_borrowed_samples(1)
                    .enable_safe_overflow(false)
                    .max_publishers(1)
                    .max_subscribers(2)
                    .max_nodes(4),
            };
            match b.open_or_create() {
                Ok(f) => return Ok(f),
                Err(e) => {
                    if let Some(fatal) = classify_open_or_create(topic, T::TYPE_NAME, e) {
                        return Err(fatal);
                    }
                    last = Some(e);
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        }
        Err(IpcError::Unavailable { topic: topic.into(), last })
    }

    fn event(
        &self,
        topic: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, IpcError> {
        event_service(&self.node, topic)
    }

    /// The semaphore event of a control topic: its own service name (`<topic>/wake`), since a
    /// service name belongs to one service type.
    fn sem_event(
        &self,
        topic: &str,
    ) -> Result<Option<iceoryx2::service::port_factory::event::PortFactory<SemService>>, IpcError> {
        match &self.sem {
            None => Ok(None),
            Some(n) => event_service(n, &sem_event_name(topic)).map(Some),
        }
    }

    /// A publisher (plus notifier) on `topic`.
    pub fn publisher<T: Sample>(&self, topic: &str, qos: Qos) -> Result<Pub<T>, IpcError> {
        let ps = self.pubsub::<T>(topic, qos)?;
        let strategy = match qos {
            Qos::Trace { block_when_full: true, .. } => BackpressureStrategy::RetryUntilDelivered,
            _ => BackpressureStrategy::DiscardData,
        };
        let publisher = ps
            .publisher_builder()
            .max_loaned_samples(1)
            .backpressure_strategy(strategy)
            .create()
            .map_err(|e| ipc_err(format!("publisher {topic}"), e))?;
        let notifier = match (qos, self.sem_event(topic)?) {
            (Qos::Control, Some(ev)) => NotifierPort::Semaphore(
                ev.notifier_builder()
                    .default_event_id(EventId::new(EVENT_DATA))
                    .create()
                    .map_err(|e| ipc_err(format!("notifier {topic} (semaphore)"), e))?,
            ),
            _ => NotifierPort::Socket(
                self.event(topic)?
                    .notifier_builder()
                    .default_event_id(EventId::new(EVENT_DATA))
                    .create()
                    .map_err(|e| ipc_err(format!("notifier {topic}"), e))?,
            ),
        };
        Ok(Pub { publisher, notifier, dropped: 0, failed: 0 })
    }

    /// A [`Tap`] on `topic` (no listener), with the queue depth of `qos`.
    pub fn tap<T: Sample>(&self, topic: &str, qos: Qos) -> Result<Tap<T>, IpcError> {
        let ps = self.pubsub::<T>(topic, qos)?;
        let depth = match qos {
            Qos::Control => CONTROL_DEPTH,
            Qos::Trace { depth, .. } => depth,
        };
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(depth)
            .create()
            .map_err(|e| ipc_err(format!("subscriber {topic}"), e))?;
        Ok(Tap { subscriber })
    }

    /// The recorder's [`Tap`] on a control topic: [`RECORDER_TAP_DEPTH`] deep.
    pub fn recorder_tap<T: Sample>(&self, topic: &str) -> Result<Tap<T>, IpcError> {
        let ps = self.pubsub::<T>(topic, Qos::Control)?;
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(RECORDER_TAP_DEPTH)
            .create()
            .map_err(|e| ipc_err(format!("subscriber {topic}"), e))?;
        Ok(Tap { subscriber })
    }

    /// A subscriber (plus listener) on `topic`.
    pub fn subscriber<T: Sample>(&self, topic: &str, qos: Qos) -> Result<Sub<T>, IpcError> {
        let Tap { subscriber } = self.tap::<T>(topic, qos)?;
        let listener = match (qos, self.sem_event(topic)?) {
            (Qos::Control, Some(ev)) => ListenerPort::Semaphore(
                ev.listener_builder().create().map_err(|e| ipc_err(format!("listener {topic} (semaphore)"), e))?,
            ),
            _ => ListenerPort::Socket(
                self.event(topic)?.listener_builder().create().map_err(|e| ipc_err(format!("listener {topic}"), e))?,
            ),
        };
        Ok(Sub { subscriber, listener, producer_events: 0 })
    }
}

/// The run's iceoryx2 configuration (its own prefix and root path). Per node, not the
/// process-global config: one launcher process runs several pipelines (scenario variants),
/// each with its own prefix.
pub(crate) fn load_config(iceoryx2_toml: &std::path::Path) -> Result<Config, IpcError> {
    let path = iceoryx2_toml.to_string_lossy().to_string();
    let fp = FilePath::new(path.as_bytes()).map_err(|e| ipc_err(format!("iceoryx2 config path {path}"), e))?;
    Config::from_file(&fp).map_err(|e| ipc_err(format!("iceoryx2 config {path}"), e))
}

/// A node of service type `S` with the run's config; signal handling is ours
/// (`SignalHandlingMode::Disabled`).
pub(crate) fn create_node<S: iceoryx2::service::Service>(node_name: &str, cfg: &Config) -> Result<Node<S>, IpcError> {
    let name = NodeName::new(node_name).map_err(|e| ipc_err("node name", e))?;
    NodeBuilder::new()
        .name(&name)
        .config(cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| ipc_err(format!("node {node_name}"), e))
}

/// The name of a control topic's semaphore event service.
pub fn sem_event_name(topic: &str) -> String {
    format!("{topic}/wake")
}

/// Opens or creates the event service `topic` (retrying briefly: start-up only).
pub(crate) fn event_service<S: iceoryx2::service::Service>(
    node: &Node<S>,
    topic: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, IpcError> {
    let name: ServiceName = topic.try_into().map_err(|e| ipc_err(topic, e))?;
    let mut last = None;
    for _ in 0..200 {
        match node
            .service_builder(&name)
            .event()
            .max_notifiers(4)
            .max_listeners(4)
            .max_nodes(10)
            .notifier_created_event(EventId::new(EVENT_NOTIFIER_CREATED))
            .notifier_dropped_event(EventId::new(EVENT_NOTIFIER_DROPPED))
            .notifier_dead_event(EventId::new(EVENT_NOTIFIER_DEAD))
            .open_or_create()
        {
            Ok(f) => return Ok(f),
            Err(e) => {
                last = Some(format!("{e:?}"));
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
    Err(IpcError::Setup { what: format!("event {topic}"), detail: last.unwrap_or_default() })
}

/// Queue depth of a control topic per subscriber. Consumers take the newest sample; the depth
/// only lets a consumer that processes in order (an estimator on the simulated clock, a shadow
/// estimator catching up) see every sample of a short backlog.
pub const CONTROL_DEPTH: usize = 8;

/// Queue depth of the recorder's taps on the control topics ([`Ipc::recorder_tap`]): the
/// control queues' own, 4 ms at 2 kHz. Latest wins as on every control queue: the producers
/// never wait for the recorder. (A deeper tap, 64, lets a recorder starved for a few ms still
/// record every sample `backdrive replay` needs; it makes the control services' largest
/// subscriber buffer 64. With it, stages of simulated-clock runs in `tests/hotswap.rs` ignored
/// SIGTERM at the stop in 3 of 4 runs, twice; the same failure was later seen once with 8
/// too, under load, so the cause is open. Until it is found the taps stay this deep.)
pub const RECORDER_TAP_DEPTH: usize = CONTROL_DEPTH;

/// Depth of the lossless trace queue (plant → recorder): 2 s at 2 kHz.
pub const TRACE_DEPTH: usize = 4096;

/// Depth of the trace queue on the simulated clock: shallower than [`CONTROL_DEPTH`], so the
/// plant (which waits when it is full) never runs more than a few cycles ahead of the recorder
/// and the recorder's latest-wins control subscriptions lose nothing: `run.mcap` is the same
/// in every sim run.
pub const SIM_TRACE_DEPTH: usize = 2;

/// Event id of a data notification.
pub const EVENT_DATA: usize = 0;
pub const EVENT_NOTIFIER_CREATED: usize = 1;
pub const EVENT_NOTIFIER_DROPPED: usize = 2;
pub const EVENT_NOTIFIER_DEAD: usize = 3;
/// Event id of a stage's own deadline thread (semaphore transport): "your deadline passed".
pub const EVENT_DEADLINE: usize = 4;

/// A subscriber without a listener, for a non-RT consumer that polls (the recorder on the
/// control topics): it adds no notification target to the producers' cycles.
pub struct Tap<T: Sample> {
    subscriber: Subscriber<ipc::Service, T, ()>,
}

impl<T: Sample> Tap<T> {
    /// Takes the oldest queued sample.
    pub fn next(&self) -> Option<T> {
        match crate::alloc::in_ipc(|| self.subscriber.receive()) {
            Ok(Some(s)) => Some(*s.payload()),
            _ => None,
        }
    }
}

/// The notifying side of a topic's event, on either transport.
pub enum NotifierPort {
    Socket(Notifier<ipc::Service>),
    Semaphore(Notifier<SemService>),
}

impl NotifierPort {
    /// Notifies every listener (the data is already in shared memory; a failed notify only
    /// delays the consumer to its deadline).
    #[inline]
    pub fn notify(&self) {
        let _ = match self {
            NotifierPort::Socket(n) => n.notify(),
            NotifierPort::Semaphore(n) => n.notify(),
        };
    }
}

/// The listening side of a topic's event, on either transport.
pub enum ListenerPort {
    Socket(Listener<ipc::Service>),
    Semaphore(Listener<SemService>),
}

/// Classifies event ids: (data seen, lifecycle events counted).
#[inline]
fn classify(id: usize, data: &mut bool, life: &mut u64) {
    match id {
        EVENT_DATA => *data = true,
        EVENT_NOTIFIER_CREATED | EVENT_NOTIFIER_DROPPED | EVENT_NOTIFIER_DEAD => *life += 1,
        _ => {}
    }
}

/// Publishing side of a topic.
pub struct Pub<T: Sample> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: NotifierPort,
    /// Samples that reached no queue (lossless trace topic full in real time).
    pub dropped: u64,
    /// Samples that could not be sent at all (loan or send failed).
    pub failed: u64,
}

impl<T: Sample> Pub<T> {
    /// Sends `value` and notifies listeners. Returns false if the sample could not be sent.
    #[inline]
    pub fn publish(&mut self, value: &T) -> bool {
        let ok = crate::alloc::in_ipc(|| {
            let Ok(sample) = self.publisher.loan_uninit() else {
                return false;
            };
            let ok = sample.write_payload(*value).send().is_ok();
            // The event service has no deadline, so notify() only fails on a broken
            // connection; the data is already in shared memory either way.
            self.notifier.notify();
            ok
        });
        self.failed += !ok as u64;
        ok
    }

    /// Sends without notifying (for topics nobody waits on).
    #[inline]
    pub fn send(&mut self, value: &T) -> bool {
        match self.send_to_queues(value) {
            Some(0) => {
                self.dropped += 1;
                true
            }
            Some(_) => true,
            None => {
                self.failed += 1;
                false
            }
        }
    }

    /// Sends without notifying and without counting: the number of subscriber queues the
    /// sample reached (0: none connected), `None` if it could not be sent.
    #[inline]
    pub fn send_to_queues(&mut self, value: &T) -> Option<usize> {
        crate::alloc::in_ipc(|| match self.publisher.loan_uninit() {
            Ok(sample) => sample.write_payload(*value).send().ok(),
            Err(_) => None,
        })
    }

    /// Forces discovery of new subscribers (call during start-up).
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = crate::alloc::in_ipc(|| self.publisher.update_connections());
    }
}

/// What a wait on a topic's event returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// At least one data notification.
    Data,
    /// Only producer lifecycle events (created, dropped, dead).
    Lifecycle,
    /// Nothing before the timeout (or a signal).
    Timeout,
}

/// Subscribing side of a topic.
pub struct Sub<T: Sample> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: ListenerPort,
    /// Producer lifecycle events seen (created, dropped, dead).
    pub producer_events: u64,
}

impl<T: Sample> Sub<T> {
    /// Drains the queue and returns the newest sample (by cycle number), if any.
    #[inline]
    pub fn latest(&self) -> Option<T> {
        let mut best: Option<T> = None;
        while let Ok(Some(s)) = crate::alloc::in_ipc(|| self.subscriber.receive()) {
            let v = *s.payload();
            if best.is_none_or(|b| v.header().cycle >= b.header().cycle) {
                best = Some(v);
            }
        }
        best
    }

    /// Drains the queue, handing every sample to `f` in arrival order (allocation-free). For
    /// consumers that arbitrate between publishers (generations) themselves.
    #[inline]
    pub fn drain_each(&self, mut f: impl FnMut(&T)) {
        while let Ok(Some(s)) = crate::alloc::in_ipc(|| self.subscriber.receive()) {
            f(s.payload());
        }
    }

    /// Takes the oldest queued sample (lossless consumers).
    #[inline]
    pub fn next(&self) -> Option<T> {
        match crate::alloc::in_ipc(|| self.subscriber.receive()) {
            Ok(Some(s)) => Some(*s.payload()),
            _ => None,
        }
    }

    /// Waits for the topic's event. The timeout is for supervision only (stop requests, dead
    /// producers), never a clock: iceoryx2 timeouts are jiffy-granular (≥ 1 ms, ~8 ms here).
    #[inline]
    pub fn wait(&mut self, timeout: Duration) -> Wake {
        let mut data = false;
        let mut life = 0u64;
        let cb =
            |ev: iceoryx2_cal::event::event_state::EventActivation| classify(ev.id.as_value(), &mut data, &mut life);
        let _ = crate::alloc::in_ipc(|| match &self.listener {
            ListenerPort::Socket(l) => l.timed_wait(cb, timeout),
            ListenerPort::Semaphore(l) => l.timed_wait(cb, timeout),
        });
        self.wake(data, life)
    }

    #[inline]
    fn wake(&mut self, data: bool, life: u64) -> Wake {
        self.producer_events += life;
        if data {
            Wake::Data
        } else if life > 0 {
            Wake::Lifecycle
        } else {
            Wake::Timeout
        }
    }

    /// Waits for the topic's event until the absolute CLOCK_MONOTONIC time `deadline_ns` at
    /// the latest. Returns at once when the deadline has passed. Allocation-free.
    ///
    /// * Socket: `ppoll` on the listener's socket with the remaining time (hrtimer-precise,
    ///   unlike iceoryx2's jiffy-granular `timed_wait`), then the events are drained without
    ///   blocking.
    /// * Semaphore: `blocking_wait`; the bound is the stage's deadline thread
    ///   ([`crate::waker::DeadlineWaker`]), which notifies this topic at the deadline. A
    ///   deadline earlier than the stage's own is not enforced here (the wait may last until
    ///   the next notification or the stage's deadline).
    #[inline]
    pub fn wait_until(&mut self, deadline_ns: u64) -> Wake {
        let now = crate::clock::now_ns();
        if now >= deadline_ns {
            return Wake::Timeout;
        }
        let mut data = false;
        let mut life = 0u64;
        match &self.listener {
            ListenerPort::Socket(l) => {
                let rem = deadline_ns - now;
                let ts = libc::timespec {
                    tv_sec: (rem / 1_000_000_000) as libc::time_t,
                    tv_nsec: (rem % 1_000_000_000) as libc::c_long,
                };
                // SAFETY: the descriptor is only used for this poll, while the listener lives.
                let fd = unsafe { l.file_descriptor().native_handle() };
                let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
                // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
                let r = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
                if r <= 0 {
                    return Wake::Timeout;
                }
                let _ = crate::alloc::in_ipc(|| l.try_wait(|ev| classify(ev.id.as_value(), &mut data, &mut life)));
            }
            ListenerPort::Semaphore(l) => {
                let _ = crate::alloc::in_ipc(|| l.blocking_wait(|ev| classify(ev.id.as_value(), &mut data, &mut life)));
            }
        }
        self.wake(data, life)
    }

    /// Consumes pending events without blocking.
    #[inline]
    pub fn drain_events(&mut self) {
        let mut data = false;
        let mut life = 0;
        let cb =
            |ev: iceoryx2_cal::event::event_state::EventActivation| classify(ev.id.as_value(), &mut data, &mut life);
        let _ = crate::alloc::in_ipc(|| match &self.listener {
            ListenerPort::Socket(l) => l.try_wait(cb),
            ListenerPort::Semaphore(l) => l.try_wait(cb),
        });
        self.producer_events += life;
    }

    /// Connects to publishers that appeared since the last call (call before the loop: the
    /// first connection maps memory and allocates).
    pub fn update_connections(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        let _ = crate::alloc::in_ipc(|| self.subscriber.update_connections());
    }

    /// Whether a sample is waiting.
    pub fn has_samples(&self) -> bool {
        crate::alloc::in_ipc(|| self.subscriber.has_samples()).unwrap_or(false)
    }
}

/// Writer side of a one-entry blackboard (key 0): a status others poll. `update` is
/// allocation-free.
pub struct StatusWriter<T: Sample> {
    _factory: iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u32>,
    _writer: iceoryx2::port::writer::Writer<ipc::Service, u32>,
    entry: iceoryx2::port::writer::EntryHandleMut<ipc::Service, u32, T>,
}

impl<T: Sample> StatusWriter<T> {
    #[inline]
    pub fn update(&self, value: T) {
        crate::alloc::in_ipc(|| self.entry.update_with_copy(value));
    }
}

/// Reader side of a [`StatusWriter`].
pub struct StatusReader<T: Sample> {
    _factory: iceoryx2::service::port_factory::blackboard::PortFactory<ipc::Service, u32>,
    _reader: iceoryx2::port::reader::Reader<ipc::Service, u32>,
    entry: iceoryx2::port::reader::EntryHandle<ipc::Service, u32, T>,
}

impl<T: Sample> StatusReader<T> {
    pub fn get(&self) -> T {
        crate::alloc::in_ipc(|| *self.entry.get())
    }
}

impl Ipc {
    /// Creates the blackboard `name` with one entry (key 0) and its writer.
    pub fn status_writer<T: Sample>(&self, name: &str, initial: T) -> Result<StatusWriter<T>, IpcError> {
        let sn: ServiceName = name.try_into().map_err(|e| ipc_err(name, e))?;
        let factory = self
            .node
            .service_builder(&sn)
            .blackboard_creator::<u32>()
            .max_readers(4)
            .max_nodes(4)
            .add::<T>(0, initial)
            .create()
            .map_err(|e| ipc_err(format!("blackboard {name}"), e))?;
        let writer = factory.writer_builder().create().map_err(|e| ipc_err(format!("writer {name}"), e))?;
        let entry = writer.entry::<T>(&0).map_err(|e| ipc_err(format!("entry {name}"), e))?;
        Ok(StatusWriter { _factory: factory, _writer: writer, entry })
    }

    /// Opens the blackboard `name` created by a [`StatusWriter`].
    pub fn status_reader<T: Sample>(&self, name: &str) -> Result<StatusReader<T>, IpcError> {
        let sn: ServiceName = name.try_into().map_err(|e| ipc_err(name, e))?;
        let factory = self
            .node
            .service_builder(&sn)
            .blackboard_opener::<u32>()
            .max_readers(4)
            .max_nodes(4)
            .open()
            .map_err(|e| ipc_err(format!("blackboard {name}"), e))?;
        let reader = factory.reader_builder().create().map_err(|e| ipc_err(format!("reader {name}"), e))?;
        let entry = reader.entry::<T>(&0).map_err(|e| ipc_err(format!("entry {name}"), e))?;
        Ok(StatusReader { _factory: factory, _reader: reader, entry })
    }
}

/// Removes the resources of dead nodes of this run's iceoryx2 domain (both service types).
/// Returns how many.
pub fn cleanup_dead_nodes(iceoryx2_toml: &std::path::Path) -> Result<usize, IpcError> {
    let cfg = load_config(iceoryx2_toml)?;
    Ok(remove_dead_nodes::<ipc::Service>(&cfg) + remove_dead_nodes::<SemService>(&cfg))
}

fn remove_dead_nodes<S: iceoryx2::service::Service>(cfg: &Config) -> usize {
    let mut n = 0;
    let _ = Node::<S>::list(cfg, |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                n += 1;
            }
        }
        CallbackProgression::Continue
    });
    n
}

/// The run's iceoryx2 configuration file: the project's template with this run's own prefix
/// and root path, so two pipelines on one host never cross-talk.
pub fn iceoryx2_toml(prefix: &str, root_path: &str) -> String {
    include_str!("../iceoryx2.toml").replace("@PREFIX@", prefix).replace("@ROOT@", root_path)
}

#[cfg(test)]
mod tests {
    use super::*;

    backdrive_types::sample_type! {
        /// A sample as one build defines it.
        pub struct LayoutA (abi 1) { pub header: CycleHeader, pub x: f64, pub y: u64 }
    }
    mod other_build {
        use backdrive_types::CycleHeader;
        backdrive_types::sample_type! {
            /// The "same" sample in another build: same name and size, fields swapped.
            pub struct LayoutA (abi 1) { pub header: CycleHeader, pub y: u64, pub x: f64 }
        }
    }

    impl Sample for other_build::LayoutA {
        const TYPE_NAME: &'static str = other_build::LayoutA::TYPE_NAME;
        fn header(&self) -> &CycleHeader {
            &self.header
        }
        fn header_mut(&mut self) -> &mut CycleHeader {
            &mut self.header
        }
    }
    impl Sample for LayoutA {
        const TYPE_NAME: &'static str = LayoutA::TYPE_NAME;
        fn header(&self) -> &CycleHeader {
            &self.header
        }
        fn header_mut(&mut self) -> &mut CycleHeader {
            &mut self.header
        }
    }

    /// iceoryx2 alone would connect these silently (same type name, size and alignment); the
    /// layout fingerprint in the type name makes the second build refuse, with a message.
    #[test]
    fn builds_with_different_layouts_refuse_to_connect() {
        let dir = std::env::temp_dir().join(format!("bd-ipc-test-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("iox2")).unwrap();
        let toml = dir.join("iceoryx2.toml");
        std::fs::write(
            &toml,
            iceoryx2_toml(&format!("bdt{}_", std::process::id()), &format!("{}/", dir.join("iox2").display())),
        )
        .unwrap();
        assert_eq!(core::mem::size_of::<LayoutA>(), core::mem::size_of::<other_build::LayoutA>());
        let ipc = Ipc::new("layout-test", &toml).unwrap();
        let _p: Pub<LayoutA> = ipc.publisher("backdrive/test/layout", Qos::Control).unwrap();
        let err = match ipc.subscriber::<other_build::LayoutA>("backdrive/test/layout", Qos::Control) {
            Err(e) => e,
            Ok(_) => panic!("a different layout must not connect"),
        };
        assert!(
            matches!(&err, IpcError::IncompatibleLayout { topic, .. } if topic == "backdrive/test/layout"),
            "{err:?}"
        );
        assert!(err.to_string().contains("different sample layout") && err.to_string().contains("rebuild"), "{err}");
        drop(_p);
        drop(ipc);
        let _ = std::fs::remove_dir_all(&dir);
        // iceoryx2 keeps its global management segment in /dev/shm under the prefix: leave none
        let prefix = format!("bdt{}_", std::process::id());
        for e in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        assert!(
            !std::fs::read_dir("/dev/shm")
                .into_iter()
                .flatten()
                .flatten()
                .any(|e| e.file_name().to_string_lossy().starts_with(&prefix)),
            "left in /dev/shm"
        );
    }
}

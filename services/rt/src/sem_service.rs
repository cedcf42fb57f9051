//! A custom iceoryx2 service type: the IPC service of `iceoryx2::service::ipc` with its event
//! (a Unix datagram socket plus a counting bitset in shared memory) replaced by
//! `iceoryx2_cal::event::SemaphoreShmCountingBitSet`: the same bitset, woken through a
//! process-shared semaphore (a futex). `bench/transport` measures one hop with each.
//!
//! Every associated type but `Event` is copied from `iceoryx2-0.10.0/src/service/ipc.rs`;
//! `ServiceInternal` is `#[doc(hidden)]` there, so the iceoryx2 version is pinned (`=0.10.0`)
//! and every process of a run must use the same type (the launcher passes the setting).
//!
//! Its Listener has no file descriptor (it cannot join a WaitSet or a `ppoll`) and its
//! `timed_wait` polls; backdrive waits in `blocking_wait` and bounds the wait with a
//! per-stage deadline thread (`crate::waker`).

use iceoryx2::prelude::ZeroCopySend;

/// iceoryx2's IPC service with the event replaced by a semaphore in shared memory.
#[derive(Debug, Clone)]
pub struct SemService {}

impl iceoryx2::service::Service for SemService {
    type StaticStorage = iceoryx2_cal::static_storage::recommended::Ipc;
    type ConfigSerializer = iceoryx2_cal::serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: std::fmt::Debug + Send + Sync + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = iceoryx2_cal::bag::recommended::Recommended;
    type DynamicStorage<T: std::fmt::Debug + Send + Sync + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = iceoryx2_cal::hash::recommended::Recommended;
    type SharedMemory =
        iceoryx2_cal::shared_memory::recommended::Ipc<iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator>;
    type ResizableSharedMemory = iceoryx2_cal::resizable_shared_memory::recommended::Ipc<
        iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator,
    >;
    type Connection = iceoryx2_cal::zero_copy_connection::recommended::Ipc;
    type Event = iceoryx2_cal::event::SemaphoreShmCountingBitSet;
    type Monitoring = iceoryx2_cal::monitoring::recommended::Ipc;
    type Reactor = iceoryx2_cal::reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<
        T: Send + std::fmt::Debug + iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable,
    > = iceoryx2_cal::arc_sync_policy::single_threaded::SingleThreaded<T>;
    type BlackboardMgmt<KeyType: Send + Sync + std::fmt::Debug + ZeroCopySend + 'static> =
        iceoryx2_cal::dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload =
        iceoryx2_cal::shared_memory::recommended::Ipc<iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<SemService> for SemService {}

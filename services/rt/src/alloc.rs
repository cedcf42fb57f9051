//! The real-time global allocator: O(1) TLSF (`rlsf`) over one preallocated static pool, with
//! allocation counters.
//!
//! iceoryx2 0.10 allocates once per `loan_uninit()` (an `Rc`), so a publishing stage cannot be
//! literally allocation-free; every such allocation is served here in bounded time from memory
//! that is mapped, prefaulted and locked (`mlockall`) before the loop starts, and the heap can
//! never grow: the pool is a fixed static array, exhaustion is an allocation failure, not a
//! `brk`/`mmap`. Our own cycle code allocates nothing; `tests/alloc_free.rs` proves it with
//! [`thread_allocations`].
//!
//! Install in a binary with
//! `#[global_allocator] static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;`

use core::alloc::{GlobalAlloc, Layout};
use core::cell::{Cell, UnsafeCell};
use core::mem::MaybeUninit;
use core::ptr::NonNull;
use core::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Size of the pool backing every allocation of the process.
pub const POOL_BYTES: usize = 16 << 20;

type Tlsf = rlsf::Tlsf<'static, u32, u32, 24, 16>;

struct Pool {
    tlsf: UnsafeCell<Tlsf>,
    memory: UnsafeCell<[MaybeUninit<u8>; POOL_BYTES]>,
    initialised: UnsafeCell<bool>,
    lock: AtomicBool,
}

// SAFETY: all access to the cells happens under `lock`.
unsafe impl Sync for Pool {}

static POOL: Pool = Pool {
    tlsf: UnsafeCell::new(Tlsf::new()),
    memory: UnsafeCell::new([MaybeUninit::uninit(); POOL_BYTES]),
    initialised: UnsafeCell::new(false),
    lock: AtomicBool::new(false),
};

/// Serve new allocations from the pool (stage processes) or from the system allocator
/// (the launcher's own work: reports, traces, plots). Frees always go back where the memory
/// came from, by address.
static USE_POOL: AtomicBool = AtomicBool::new(true);

/// Switches this process to the system allocator for new allocations (non-real-time
/// commands of the `backdrive` binary). Memory already taken from the pool is still freed
/// into it.
pub fn use_system_allocator() {
    USE_POOL.store(false, Ordering::Relaxed);
}

fn in_pool(p: *mut u8) -> bool {
    let base = POOL.memory.get() as usize;
    let a = p as usize;
    a >= base && a < base + POOL_BYTES
}

static ALLOCS: AtomicU64 = AtomicU64::new(0);
static FREES: AtomicU64 = AtomicU64::new(0);
static IN_USE: AtomicU64 = AtomicU64::new(0);
static PEAK: AtomicU64 = AtomicU64::new(0);
static FAILURES: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static THREAD_ALLOCS: Cell<u64> = const { Cell::new(0) };
}

/// Process-wide allocation statistics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct AllocStats {
    /// Allocations (including reallocations) since start.
    pub allocations: u64,
    pub frees: u64,
    /// Bytes currently allocated.
    pub in_use_bytes: u64,
    /// Highest `in_use_bytes` since start (or since [`reset_peak`]).
    pub peak_bytes: u64,
    /// Allocation requests the pool could not serve.
    pub failures: u64,
    /// Pool size.
    pub pool_bytes: u64,
}

/// Current process-wide statistics (reads a few atomics; allocation-free).
pub fn stats() -> AllocStats {
    AllocStats {
        allocations: ALLOCS.load(Ordering::Relaxed),
        frees: FREES.load(Ordering::Relaxed),
        in_use_bytes: IN_USE.load(Ordering::Relaxed),
        peak_bytes: PEAK.load(Ordering::Relaxed),
        failures: FAILURES.load(Ordering::Relaxed),
        pool_bytes: POOL_BYTES as u64,
    }
}

/// Restarts peak tracking from the current use (call when the loop starts).
pub fn reset_peak() {
    PEAK.store(IN_USE.load(Ordering::Relaxed), Ordering::Relaxed);
}

/// Allocations made by the calling thread through [`RtAllocator`] (for tests).
pub fn thread_allocations() -> u64 {
    THREAD_ALLOCS.with(|c| c.get())
}

thread_local! {
    // `const` initialiser, no destructor: allocation-free to touch.
    static IPC_ALLOCS: Cell<u64> = const { Cell::new(0) };
}

/// Runs `f`, a call into iceoryx2, and books this thread's allocations inside it as IPC's
/// (iceoryx2 0.10 allocates once per `loan_uninit`, and in bursts when a peer connects).
/// Every iceoryx2 call of the loop goes through this (`ipc.rs`), so that
/// [`OwnAllocations`] can tell the project's own code from iceoryx2's.
#[inline]
pub fn in_ipc<R>(f: impl FnOnce() -> R) -> R {
    let before = thread_allocations();
    let r = f();
    let d = thread_allocations() - before;
    if d > 0 {
        let _ = IPC_ALLOCS.try_with(|c| c.set(c.get() + d));
    }
    r
}

/// This thread's allocations made inside [`in_ipc`].
pub fn thread_ipc_allocations() -> u64 {
    IPC_ALLOCS.with(|c| c.get())
}

/// The allocations this thread's own code (everything but [`in_ipc`] calls) made since
/// [`OwnAllocations::begin`]: the real-time contract is that a cycle's is zero. The stage and
/// plant loops assert it around every cycle in debug builds (all end-to-end tests run those).
#[derive(Debug, Clone, Copy)]
pub struct OwnAllocations {
    total: u64,
    ipc: u64,
}

impl OwnAllocations {
    #[inline]
    pub fn begin() -> Self {
        OwnAllocations { total: thread_allocations(), ipc: thread_ipc_allocations() }
    }
    #[inline]
    pub fn since(&self) -> u64 {
        (thread_allocations() - self.total) - (thread_ipc_allocations() - self.ipc)
    }
}

/// Touches every page of the pool so no allocation in the loop page-faults (call before
/// `mlockall`, which then keeps it resident).
pub fn prefault_pool() {
    with_pool(|_| ());
    let base = POOL.memory.get() as *mut u8;
    let mut off = 0;
    while off < POOL_BYTES {
        // SAFETY: in-bounds volatile read of the pool; reading uninitialised bytes through a
        // raw pointer as u8 is only used to fault the page in.
        unsafe { core::ptr::read_volatile(base.add(off)) };
        off += 4096;
    }
}

/// Faults every page of the pool in as a private, writable page (a read would map the shared
/// zero page): each page is read and the same byte written back, under the pool's lock, so
/// live blocks are unchanged. With `MCL_ONFAULT` each page is locked as it is faulted.
pub fn prefault_pool_writable() {
    with_pool(|_| {
        let base = POOL.memory.get() as *mut u8;
        let mut off = 0;
        while off < POOL_BYTES {
            // SAFETY: in-bounds; the allocator lock is held, so no block changes meanwhile, and
            // the byte written is the byte read.
            unsafe {
                let p = base.add(off);
                core::ptr::write_volatile(p, core::ptr::read_volatile(p));
            }
            off += 4096;
        }
    });
}

fn with_pool<R>(f: impl FnOnce(&mut Tlsf) -> R) -> R {
    while POOL.lock.compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed).is_err() {
        core::hint::spin_loop();
    }
    // SAFETY: exclusive access under the lock.
    let r = unsafe {
        let tlsf = &mut *POOL.tlsf.get();
        let init = &mut *POOL.initialised.get();
        if !*init {
            let mem: &'static mut [MaybeUninit<u8>; POOL_BYTES] = &mut *POOL.memory.get();
            tlsf.insert_free_block(&mut mem[..]);
            *init = true;
        }
        f(tlsf)
    };
    POOL.lock.store(false, Ordering::Release);
    r
}

fn count_alloc(size: usize) {
    ALLOCS.fetch_add(1, Ordering::Relaxed);
    let now = IN_USE.fetch_add(size as u64, Ordering::Relaxed) + size as u64;
    PEAK.fetch_max(now, Ordering::Relaxed);
    let _ = THREAD_ALLOCS.try_with(|c| c.set(c.get() + 1));
}

/// The TLSF global allocator (see the module docs).
pub struct RtAllocator;

unsafe impl GlobalAlloc for RtAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !USE_POOL.load(Ordering::Relaxed) {
            // SAFETY: forwarding the caller's layout.
            return unsafe { std::alloc::System.alloc(layout) };
        }
        match with_pool(|t| t.allocate(layout)) {
            Some(p) => {
                count_alloc(layout.size());
                p.as_ptr()
            }
            None => {
                FAILURES.fetch_add(1, Ordering::Relaxed);
                core::ptr::null_mut()
            }
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if !ptr.is_null() && !in_pool(ptr) {
            // SAFETY: memory outside the pool came from the system allocator.
            return unsafe { std::alloc::System.dealloc(ptr, layout) };
        }
        if let Some(p) = NonNull::new(ptr) {
            // SAFETY: `p` came from this pool with this alignment.
            with_pool(|t| unsafe { t.deallocate(p, layout.align()) });
            FREES.fetch_add(1, Ordering::Relaxed);
            IN_USE.fetch_sub(layout.size() as u64, Ordering::Relaxed);
        }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !ptr.is_null() && !in_pool(ptr) {
            // SAFETY: memory outside the pool came from the system allocator.
            return unsafe { std::alloc::System.realloc(ptr, layout, new_size) };
        }
        if !USE_POOL.load(Ordering::Relaxed) && !ptr.is_null() {
            // Move a pool block to the system allocator.
            let Ok(nl) = Layout::from_size_align(new_size, layout.align()) else {
                return core::ptr::null_mut();
            };
            // SAFETY: a new block of the new size; copy the smaller size; free the old block.
            unsafe {
                let q = std::alloc::System.alloc(nl);
                if !q.is_null() {
                    core::ptr::copy_nonoverlapping(ptr, q, layout.size().min(new_size));
                    self.dealloc(ptr, layout);
                }
                return q;
            }
        }
        let Some(p) = NonNull::new(ptr) else {
            return core::ptr::null_mut();
        };
        let Ok(new_layout) = Layout::from_size_align(new_size, layout.align()) else {
            return core::ptr::null_mut();
        };
        // SAFETY: `p` came from this pool with `layout`.
        match with_pool(|t| unsafe { t.reallocate(p, new_layout) }) {
            Some(q) => {
                count_alloc(new_size);
                FREES.fetch_add(1, Ordering::Relaxed);
                IN_USE.fetch_sub(layout.size() as u64, Ordering::Relaxed);
                q.as_ptr()
            }
            None => {
                FAILURES.fetch_add(1, Ordering::Relaxed);
                core::ptr::null_mut()
            }
        }
    }
}

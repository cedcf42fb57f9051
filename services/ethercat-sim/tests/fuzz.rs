//! No frame crashes the emulator (issue #30 item 2): a deterministic fuzz test. A seeded PRNG
//! (splitmix64) mutates frames taken from ethercrab's captures of a real start-up
//! (`tests/captures/`, see `captures.rs`) and from a normal start-up of the emulator
//! (`testing::startup_frames`, the cyclic LRW, SDO requests, mailbox writes of every protocol),
//! and makes random ones: bit flips, interesting bytes, rewritten datagram headers (command,
//! address, length, the "more" bit), truncations and extensions, SyncManager and FMMU
//! configurations anywhere in the address space (mailboxes moved and resized as SOEM's
//! `amend_mbx` does), mailbox headers of any type and length. Each session starts from a fresh
//! emulator in INIT, PRE-OP or OP; the drive's period runs between frames, faults are injected.
//!
//! Asserted for every frame: no panic (a panic fails the test; the `ethercat-sim` binary, built
//! with `panic = "abort"`, would exit 134), a reply of the request's length with every datagram's
//! header echoed (or none), and working counters a real ESC gives (ETG.1000.4 §5.3, the ESC
//! datasheets' register and SyncManager rules):
//! - per datagram, at most 1 for a read or a write, at most 3 for a read-write (APRW/FPRW/BRW/LRW);
//! - for the first datagram of a frame (whose ESC state is known before the frame):
//!   0 for NOP and unknown commands, for a position/station address that is not this device's,
//!   for a register access entirely beyond the process RAM the ESC declares (register 0x0006:
//!   8 KiB from 0x1000, so from 0x3000 on), for a logical access that no active FMMU covers, and
//!   for a read of the mailbox-in buffer (SM1) while it is empty (0x080D bit 3 clear).
//!
//! The count is `BD_FUZZ_FRAMES` (default 1 000 000, about 2 s), the seed `BD_FUZZ_SEED`;
//! `BD_FUZZ_SECONDS` runs for that long instead (the long run: frames counted and printed).

use backdrive_cia402::Scaling;
use ethercat_sim::esc::{cmd, reg};
use ethercat_sim::testing::datagrams;
use ethercat_sim::{sii, testing, Emulator, NoPhysics, ETHERTYPE, MAX_FRAME};
use std::cell::RefCell;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
    fn pick<T: Copy>(&mut self, v: &[T]) -> T {
        v[self.below(v.len())]
    }
}

/// Addresses a master or an attacker would aim at: register blocks, SyncManagers, FMMUs, the
/// SII, the mailboxes and process data, the end of the process RAM and beyond.
const ADDRESSES: [u16; 26] = [
    0x0000, 0x0006, 0x0010, 0x0120, 0x0130, 0x0134, 0x0400, 0x0420, 0x0500, 0x0502, 0x0508, 0x0600, 0x0610, 0x0670,
    0x0680, 0x0800, 0x0808, 0x0810, 0x0818, 0x0838, 0x0900, 0x1000, 0x1080, 0x1100, 0x2FF8, 0x3000,
];
/// The end of the process RAM register 0x0006 declares (8 KiB from 0x1000).
const RAM_END: usize = 0x1000 + 8 * 1024;
const INTERESTING: [u8; 9] = [0x00, 0x01, 0x02, 0x7F, 0x80, 0xFE, 0xFF, 0x10, 0x40];

/// The seed corpus: the master's frames of ethercrab's two captures, a normal start-up, the
/// cyclic frame, SDO requests and mailbox writes of every mailbox type.
fn corpus() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    for name in ["replay-ek1914-el3004-mailbox.pcapng", "replay-ek1914-el3004-configure.pcapng"] {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/captures").join(name);
        let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let frames = testing::pcapng_frames(&bytes).expect("parse the capture");
        v.extend(frames.into_iter().filter(|f| f.len() >= 14 && f[6..12] == testing::MASTER_MAC));
    }
    assert!(v.len() > 600, "{} captured master frames", v.len());
    v.extend(testing::startup_frames());
    v.push(testing::lrw_frame());
    for body in [
        [0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0],
        [0x40, 0x00, 0x1C, 0x00, 0, 0, 0, 0],
        [0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0],
        [0x50, 0x18, 0x10, 0x00, 0, 0, 0, 0],
        [0x2F, 0x60, 0x60, 0x00, 8, 0, 0, 0],
        [0x60, 0, 0, 0, 0, 0, 0, 0],
        [0x21, 0x00, 0x16, 0x00, 0x40, 0, 0, 0],
    ] {
        v.push(testing::frame(cmd::FPWR, 0x1000, sii::MBX_OUT_START, &testing::sdo_mailbox(body, 128)));
    }
    for kind in 0..16u8 {
        let mut m = testing::sdo_mailbox([0x40, 0x00, 0x10, 0, 0, 0, 0, 0], 128);
        m[5] = kind | 0x20;
        v.push(testing::frame(cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m));
    }
    // SDO information: OD list, object and entry descriptions.
    for body in [[0x01, 0, 0, 0, 0x01, 0, 0, 0], [0x03, 0, 0, 0, 0x18, 0x10, 0, 0], [0x05, 0, 0, 0, 0x18, 0x10, 1, 7]] {
        let mut m = testing::sdo_mailbox(body, 128);
        m[0..2].copy_from_slice(&8u16.to_le_bytes());
        m[6..8].copy_from_slice(&(8u16 << 12).to_le_bytes());
        v.push(testing::frame(cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m));
    }
    v.push(testing::frame(cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 128]));
    v.push(testing::frame(cmd::FPRD, 0x1000, reg::SM0 + 13, &[0]));
    v
}

/// A frame with a few datagrams of random commands, addresses and lengths.
fn random_datagrams(rng: &mut Rng) -> Vec<u8> {
    let mut f = vec![0xFFu8; 6];
    f.extend_from_slice(&testing::MASTER_MAC);
    f.extend_from_slice(&ETHERTYPE.to_be_bytes());
    f.extend_from_slice(&[0, 0]);
    let n = 1 + rng.below(4);
    for i in 0..n {
        let len = match rng.below(4) {
            0 => rng.below(4),
            1 => rng.pick(&[8usize, 16, 64, 128, 256]),
            _ => rng.below(300),
        };
        let command = if rng.chance(8) { rng.below(256) as u8 } else { rng.below(15) as u8 };
        let adp = match rng.below(4) {
            0 => 0,
            1 => 0x1000,
            2 => rng.next() as u16,
            _ => 0xFFFF,
        };
        let ado =
            if rng.chance(3) { rng.next() as u16 } else { rng.pick(&ADDRESSES).wrapping_add(rng.below(16) as u16) };
        f.extend_from_slice(&[command, rng.next() as u8]);
        f.extend_from_slice(&adp.to_le_bytes());
        f.extend_from_slice(&ado.to_le_bytes());
        let more = if i + 1 < n { 0x8000 } else { 0 };
        f.extend_from_slice(&((len as u16) | more).to_le_bytes());
        f.extend_from_slice(&[0, 0]);
        for _ in 0..len {
            f.push(if rng.chance(2) { 0 } else { rng.next() as u8 });
        }
        f.extend_from_slice(&(rng.below(4) as u16).to_le_bytes());
        if f.len() > MAX_FRAME - 40 {
            break;
        }
    }
    let l = (f.len() - 16) as u16;
    f[14..16].copy_from_slice(&(l | 0x1000).to_le_bytes());
    f.resize(f.len().max(60), 0);
    f.truncate(MAX_FRAME);
    f
}

/// A SyncManager or FMMU configuration anywhere (mailboxes moved and resized).
fn random_config(rng: &mut Rng) -> Vec<u8> {
    if rng.chance(2) {
        let n = rng.below(8) as u16;
        let start = match rng.below(3) {
            0 => rng.pick(&[0x1000u16, 0x1040, 0x1080, 0x1100, 0x2F80, 0x2FFF, 0x3000, 0xFFF0]),
            1 => 0x1000 + rng.below(0x2000) as u16,
            _ => rng.next() as u16,
        };
        let len = match rng.below(3) {
            0 => rng.pick(&[0u16, 1, 16, 34, 64, 128, 512, 1024, 0xFFFF]),
            1 => rng.below(256) as u16,
            _ => rng.next() as u16,
        };
        let r = rng.next();
        let control = rng.pick(&[0x26u8, 0x22, 0x64, 0x20, 0x24, 0x02, 0x06, r as u8]);
        let mut b = testing::sm_bytes(start, len, control);
        if rng.chance(6) {
            b[6] = 0; // disabled
        }
        testing::frame(rng.pick(&[cmd::FPWR, cmd::APWR, cmd::BWR]), rng.pick(&[0x1000, 0]), reg::SM0 + 8 * n, &b)
    } else {
        let n = rng.below(8) as u16;
        let mut b = [0u8; 16];
        let logical = if rng.chance(2) { rng.below(64) as u32 } else { rng.next() as u32 };
        b[0..4].copy_from_slice(&logical.to_le_bytes());
        b[4..6].copy_from_slice(&(rng.pick(&[1u16, 5, 13, 18, 300, 0xFFFF])).to_le_bytes());
        b[7] = 7;
        let r = rng.next();
        let phys = rng.pick(&[0x1100u16, 0x1180, 0x1000, 0x1080, 0x0000, 0x2FF0, 0xFFF0, r as u16]);
        b[8..10].copy_from_slice(&phys.to_le_bytes());
        b[11] = rng.below(4) as u8;
        b[12] = rng.below(2) as u8;
        testing::frame(cmd::FPWR, 0x1000, reg::FMMU0 + 16 * n, &b)
    }
}

/// A mailbox write with a random header (length, type, counter) and random service bytes.
fn random_mailbox(rng: &mut Rng) -> Vec<u8> {
    let size = rng.pick(&[128usize, 64, 34, 16, 200]);
    let mut m = vec![0u8; size];
    for b in m.iter_mut().skip(6).take(24) {
        *b = if rng.chance(3) { rng.pick(&INTERESTING) } else { rng.next() as u8 };
    }
    let r = rng.next();
    let len = rng.pick(&[0u16, 4, 8, 10, 12, 0x7A, 0xFFFF, r as u16]);
    m[0..2].copy_from_slice(&len.to_le_bytes());
    let r = rng.next();
    m[5] = rng.pick(&[0x03u8, 0x13, 0x04, 0x02, 0x05, 0x0F, 0x01, r as u8]);
    if rng.chance(2) {
        let service = rng.pick(&[2u16, 8, 1, 3, 4, 5, 6, 7, 9, 15]);
        m[6..8].copy_from_slice(&(service << 12).to_le_bytes());
        let r = rng.next();
        m[8] = rng.pick(&[0x40, 0x50, 0x60, 0x70, 0x2F, 0x23, 0x21, 0x31, 0x01, 0x03, 0x05, 0x81, r as u8]);
        m[9..11].copy_from_slice(&rng.pick(&[0x1000u16, 0x1008, 0x1018, 0x1C00, 0x1600, 0x1A00, 0x6060]).to_le_bytes());
    }
    let start = rng.pick(&[sii::MBX_OUT_START, sii::MBX_OUT_START, 0x1040, 0x1100]);
    testing::frame(cmd::FPWR, rng.pick(&[0x1000, 0x1000, 0x1001]), start, &m)
}

fn mutate(rng: &mut Rng, f: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(4) {
        let n = f.len().max(1);
        match rng.below(8) {
            0 => {
                let i = rng.below(n);
                if i < f.len() {
                    f[i] ^= 1 << rng.below(8);
                }
            }
            1 => {
                let i = 14 + rng.below(n.saturating_sub(14).max(1));
                if i < f.len() {
                    f[i] = rng.pick(&INTERESTING);
                }
            }
            2 => {
                // A datagram header field.
                let d = datagrams(f);
                if let Some(&(o, ..)) = d.get(rng.below(d.len())) {
                    match rng.below(5) {
                        0 => f[o] = rng.below(16) as u8,
                        1 => f[o + 2..o + 4].copy_from_slice(&rng.pick(&[0u16, 0x1000, 0x1001, 0xFFFF]).to_le_bytes()),
                        2 => f[o + 4..o + 6].copy_from_slice(&rng.pick(&ADDRESSES).to_le_bytes()),
                        3 => f[o + 6..o + 8].copy_from_slice(&(rng.next() as u16).to_le_bytes()),
                        _ => f[o + 7] ^= 0x80,
                    }
                }
            }
            3 => f.truncate(rng.below(n + 1)),
            4 => {
                for _ in 0..rng.below(200) {
                    f.push(rng.next() as u8);
                }
                f.truncate(MAX_FRAME);
            }
            5 => {
                if f.len() >= 16 {
                    let r = rng.next();
                    let l = rng.pick(&[0u16, 12, 0x07FF, r as u16]);
                    f[14..16].copy_from_slice(&l.to_le_bytes());
                }
            }
            6 => {
                // The working counter fields: a real ESC adds to whatever comes in.
                for (o, _, _, _, len, _) in datagrams(f) {
                    let w = o + 10 + len;
                    f[w..w + 2].copy_from_slice(&rng.pick(&[0xFFFFu16, 0xFFFE, 1]).to_le_bytes());
                }
            }
            _ => {
                if f.len() > 14 {
                    f[12] = rng.pick(&[0x88, 0x08, 0x86]);
                    f[13] = rng.pick(&[0xA4, 0x00, 0xDD]);
                }
            }
        }
    }
}

/// The ESC state the first datagram of a frame meets.
struct Before {
    station: u16,
    /// Active FMMUs: (logical start, length).
    fmmus: Vec<(u64, u64)>,
    /// SM1 as a read mailbox, empty: its buffer (start, end).
    empty_mailbox_in: Option<(usize, usize)>,
}

fn before(e: &Emulator<NoPhysics>) -> Before {
    let m = &e.esc.mem;
    let le16 = |a: usize| u16::from_le_bytes([m[a], m[a + 1]]);
    let fmmus = (0..8)
        .map(|n| reg::FMMU0 as usize + 16 * n)
        .filter(|&a| m[a + 12] & 1 != 0 && m[a + 11] & 0x03 != 0 && le16(a + 4) > 0)
        .map(|a| (u32::from_le_bytes(m[a..a + 4].try_into().unwrap()) as u64, le16(a + 4) as u64))
        .collect();
    let sm1 = reg::SM0 as usize + 8;
    let (start, len) = (le16(sm1) as usize, le16(sm1 + 2) as usize);
    let empty_mailbox_in = (m[sm1 + 6] & 1 != 0 && m[sm1 + 4] & 0x0F == 0x02 && len > 0 && m[sm1 + 5] & 0x08 == 0)
        .then_some((start, start + len));
    Before { station: e.esc.station_address(), fmmus, empty_mailbox_in }
}

/// The working counter a real ESC must give the first datagram, if it must be 0.
fn must_be_zero(b: &Before, c: u8, adp: u16, ado: u16, len: usize) -> Option<&'static str> {
    let (a, z) = (ado as usize, ado as usize + len);
    let reads =
        matches!(c, cmd::APRD | cmd::FPRD | cmd::BRD | cmd::APRW | cmd::FPRW | cmd::BRW | cmd::ARMW | cmd::FRMW);
    let addressed = match c {
        cmd::APRD | cmd::APWR | cmd::APRW | cmd::ARMW => adp == 0,
        cmd::FPRD | cmd::FPWR | cmd::FPRW | cmd::FRMW => adp == b.station,
        cmd::BRD | cmd::BWR | cmd::BRW => true,
        cmd::LRD | cmd::LWR | cmd::LRW => {
            let (s, e) = ((adp as u64) | ((ado as u64) << 16), ((adp as u64) | ((ado as u64) << 16)) + len as u64);
            return (len > 0 && !b.fmmus.iter().any(|&(fs, fl)| s < fs + fl && e > fs))
                .then_some("a logical access no FMMU covers");
        }
        _ => return Some("NOP or an unknown command"),
    };
    if !addressed {
        Some("another device's address")
    } else if len > 0 && a >= RAM_END && z <= 0x1_0000 {
        Some("beyond the declared process RAM")
    } else if let (true, Some((s, e))) = (reads && len > 0, b.empty_mailbox_in) {
        (a < e && z > s).then_some("a read of the empty mailbox-in")
    } else {
        None
    }
}

thread_local! {
    static CURRENT: RefCell<(u64, Vec<u8>)> = const { RefCell::new((0, Vec::new())) };
}

#[test]
fn no_frame_crashes_the_emulator_and_working_counters_are_an_escs() {
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<u64>().ok());
    let seconds = env("BD_FUZZ_SECONDS");
    let frames = if seconds.is_some() { u64::MAX } else { env("BD_FUZZ_FRAMES").unwrap_or(1_000_000) };
    let deadline = seconds.map(|s| std::time::Instant::now() + std::time::Duration::from_secs(s));
    let seed: u64 = env("BD_FUZZ_SEED").unwrap_or(0x00BD_F022);
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        CURRENT.with(|c| {
            let (k, f) = &*c.borrow();
            let hex: String = f.iter().map(|b| format!("{b:02x}")).collect();
            eprintln!("fuzz: seed {seed} frame {k} (BD_FUZZ_SEED={seed}) crashed the emulator: {hex}");
        });
        default_hook(info)
    }));
    let corpus = corpus();
    let mut rng = Rng(seed);
    let id = sii::Identity { vendor_id: 0xB4D, product_code: 0x10402, revision: 1, serial: 1 };
    let new = || Emulator::new(id, Scaling::new(1000, 1.0, 1.0), NoPhysics);
    let (mut emu, mut t_ns, mut k) = (new(), 0u64, 0u64);
    let mut reply = vec![0u8; MAX_FRAME + 64];
    let mut late = vec![0u8; MAX_FRAME + 64];
    let (mut answered, mut zero_checked, mut sessions) = (0u64, 0u64, 0u64);
    let mut tried = 0u64;
    for n in 0..frames {
        if n % 1000 == 0 && deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            break;
        }
        tried += 1;
        if n % 1000 == 0 {
            // A new session: a fresh emulator in INIT, or through a normal start-up to OP (with
            // the mailboxes moved and resized, as SOEM's `amend_mbx` does, now and then).
            sessions += 1;
            emu = new();
            if rng.chance(3) {
                emu.esc.mem[reg::WATCHDOG_SM_TIME as usize] = 0; // some sessions without the watchdog
                emu.esc.mem[reg::WATCHDOG_SM_TIME as usize + 1] = 0;
            }
            let start = testing::startup_frames();
            let upto = rng.pick(&[0, 4, 6, start.len()]);
            for f in &start[..upto] {
                emu.process(f, &mut reply);
            }
            if rng.chance(2) {
                let f = testing::frame(cmd::FPWR, 0x1000, reg::SM0, &testing::sm_bytes(0x1000, 64, 0x26));
                emu.process(&f, &mut reply);
            }
        }
        let mut f = match rng.below(10) {
            0 => random_datagrams(&mut rng),
            1 => random_config(&mut rng),
            2 => random_mailbox(&mut rng),
            3 => {
                let mut f = vec![0xFFu8; 6];
                f.extend_from_slice(&testing::MASTER_MAC);
                f.extend_from_slice(&ETHERTYPE.to_be_bytes());
                for _ in 0..rng.below(MAX_FRAME - 14) {
                    f.push(rng.next() as u8);
                }
                f
            }
            _ => {
                let mut f = corpus[rng.below(corpus.len())].clone();
                if !rng.chance(4) {
                    mutate(&mut rng, &mut f);
                }
                f
            }
        };
        if rng.chance(50) {
            f.push(0); // one byte too many for a reply buffer of the frame's length
        }
        match rng.below(200) {
            0 => emu.inject.drop_frames += 1,
            1 => emu.inject.late_frames += 1,
            2 => emu.inject.wrong_wkc_frames += 1,
            3 => emu.inject.drive_fault = Some(rng.next() as u16),
            _ => {}
        }
        CURRENT.with(|c| *c.borrow_mut() = (n, f.clone()));
        let b = before(&emu);
        let injecting = emu.inject != Default::default();
        let buf = if rng.chance(20) { &mut reply[..f.len().saturating_sub(1)] } else { &mut reply[..] };
        let m = emu.process(&f, buf);
        let _ = emu.take_late(&mut late);
        if rng.chance(4) {
            t_ns += if rng.chance(100) { rng.next() % 1_000_000_000 } else { 400_000 + rng.next() % 200_000 };
            k += 1;
            emu.step(k, t_ns);
        }
        if m == 0 {
            continue;
        }
        answered += 1;
        assert_eq!(m, f.len(), "frame {n}: a reply of the request's length");
        assert!(m <= MAX_FRAME, "frame {n}: reply of {m} bytes");
        let (q, r) = (datagrams(&f), datagrams(&reply[..m]));
        assert_eq!(q.len(), r.len(), "frame {n}: the reply's datagrams");
        for (i, (&(o, c, adp, ado, len, _), &(ro, rc, _, rado, rlen, _))) in q.iter().zip(&r).enumerate() {
            assert_eq!((o, c, ado, len), (ro, rc, rado, rlen), "frame {n} datagram {i}: header echoed");
            let w = |x: &[u8]| u16::from_le_bytes([x[o + 10 + len], x[o + 11 + len]]);
            let added = w(&reply[..m]).wrapping_sub(w(&f));
            if injecting {
                continue; // a wrong working counter on purpose
            }
            let most = if matches!(c, cmd::APRW | cmd::FPRW | cmd::BRW | cmd::LRW) { 3 } else { 1 };
            assert!(added <= most, "frame {n} datagram {i}: command {c} added {added} to the working counter");
            if i == 0 {
                if let Some(why) = must_be_zero(&b, c, adp, ado, len) {
                    zero_checked += 1;
                    assert_eq!(
                        added, 0,
                        "frame {n}: command {c} adp {adp:#06x} ado {ado:#06x} len {len}: {why} must give 0"
                    );
                }
            }
        }
        let al = emu.esc.mem[reg::AL_STATUS as usize] & 0x0F;
        assert!([1, 2, 4, 8].contains(&al), "frame {n}: AL status {al:#x}");
    }
    println!(
        "fuzz: {tried} frames (seed {seed}), {sessions} sessions, {answered} answered, \
         {zero_checked} first datagrams a real ESC leaves at working counter 0"
    );
    assert!(answered > tried / 3, "most frames are EtherCAT frames that get a reply ({answered})");
}

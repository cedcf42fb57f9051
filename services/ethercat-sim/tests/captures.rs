//! Layer 3: the emulator against real hardware. ethercrab ships Wireshark captures of its own
//! start-up against real Beckhoff devices (`tests/*.pcapng` in the crate). This test reads two
//! of them, pinned in this repository (`tests/captures/`, copied from ethercrab 0.7.1, MIT OR
//! Apache-2.0: see its README; a missing one fails the test), takes every frame the master sent, and
//! feeds it to the emulator placed where the EL3004 analogue-input terminal sat (the second
//! SubDevice, station 0x1001, behind an EK1914 coupler): datagrams addressed by position see
//! the ADP the coupler would have incremented. The emulator's replies are then compared with
//! the EL3004's real replies in the capture, in *structure* (the values differ: it is a
//! different device).
//!
//! Compared:
//! 1. **Working counters per datagram command type**: for every datagram addressed to the
//!    EL3004 (FPRD/FPWR/FPRW to 0x1001, APRD/APWR to position 1) the emulator's working counter
//!    equals the real one, register reads, register writes, SII and mailbox accesses included;
//!    broadcasts (BRD/BWR) count one per device (the real counter is the number of devices on
//!    the segment times the emulator's); datagrams to the coupler (0x1000, position 0) get 0 from
//!    the emulator.
//! 2. **SII content layout**: the EL3004's EEPROM words that ethercrab read (reassembled from
//!    the SII address writes to 0x0504 and the data reads of 0x0508) and the emulator's EEPROM
//!    read through the same registers, parsed by one ETG.2010 walker: the identity words
//!    0x08–0x0F (vendor id non-zero), the standard mailbox words 0x18–0x1B (equal: both
//!    0x1000/128 out, 0x1080/128 in), the mailbox protocols word 0x1C (CoE bit set), and the
//!    category chain from word 0x40 (headers type + word length; both have strings, general,
//!    FMMU and SyncManager categories, in the same order; the emulator's chain ends with 0xFFFF,
//!    the EL3004's is known only as far as ethercrab walked it, 58 words). Category contents
//!    (general = 16 words, SyncManager = 8 bytes per SM with SM0/SM1 the mailbox of words
//!    0x18/0x1A, string lengths adding up) are checked where they were read: fully for the
//!    emulator, not at all for the EL3004 (ethercrab read its headers only).
//!
//! The first run of this comparison found a real difference, since fixed in `esc.rs`: both
//! Beckhoff ESCs leave the working counter at 0 for registers they do not implement (FMMUs
//! 8–15, SyncManagers 8–15, the DC registers from 0x0910), where the emulator counted every
//! access.
//! 3. **Mailbox framing**: every mailbox reply the EL3004 gave to a CoE request (its SM1 read
//!    after a request) is compared with the emulator's reply to the same request: the mailbox
//!    header (length field = 10 for expedited/abort replies and within the mailbox, type CoE,
//!    counter 1..7), the CoE header's service (SDO response, or SDO request for an abort), and
//!    the SDO reply's index/sub-index echoing the request.
//!
//! Not compared: values (vendor, product, names, process data), the SDO outcome for objects
//! the emulator does not have (the captures read/write Beckhoff objects such as 0x100A and
//! 0xF008: the emulator aborts with 0x06020000 where the EL3004 answers, same framing), the
//! logical datagrams (LRD/LWR/LRW: the process-data layout is the EL3004's), distributed
//! clocks (FRMW and the DC registers go to the coupler; the emulator reports no DC), timing.

use backdrive_cia402::Scaling;
use ethercat_sim::esc::cmd;
use ethercat_sim::testing::datagrams;
use ethercat_sim::{sii, Emulator, NoPhysics, MAX_FRAME};
use std::collections::BTreeMap;
use std::path::PathBuf;

const MASTER_MAC: [u8; 6] = [0x10; 6];
/// Where the EL3004 sat in the captures.
const STATION: u16 = 0x1001;
const POSITION: u16 = 1;

/// The two captures of ethercrab 0.7.1 this test compares with, pinned in `tests/captures/`.
const CAPTURES: [&str; 2] = ["replay-ek1914-el3004-mailbox.pcapng", "replay-ek1914-el3004-configure.pcapng"];

fn capture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/captures").join(name)
}

/// The master's frames and the real replies, paired by the first datagram's index.
fn pairs(frames: &[Vec<u8>]) -> Vec<(Vec<u8>, Vec<u8>)> {
    let mut out = Vec::new();
    let mut used = vec![false; frames.len()];
    for (i, f) in frames.iter().enumerate() {
        if f[6..12] != MASTER_MAC || f.len() < 18 {
            continue;
        }
        let reply = (i + 1..frames.len().min(i + 64))
            .find(|&j| !used[j] && frames[j][6..12] != MASTER_MAC && frames[j].len() >= 18 && frames[j][17] == f[17]);
        if let Some(j) = reply {
            used[j] = true;
            out.push((f.clone(), frames[j].clone()));
        }
    }
    out
}

/// The frame as it reaches the second SubDevice: the first one incremented the ADP of every
/// position-addressed and broadcast datagram.
fn behind_first_subdevice(f: &[u8]) -> Vec<u8> {
    let mut g = f.to_vec();
    for (o, c, adp, ..) in datagrams(f) {
        if matches!(c, cmd::APRD | cmd::APWR | cmd::APRW | cmd::ARMW | cmd::BRD | cmd::BWR | cmd::BRW) {
            g[o + 2..o + 4].copy_from_slice(&adp.wrapping_add(POSITION).to_le_bytes());
        }
    }
    g
}

fn emulator() -> Emulator<NoPhysics> {
    let id = sii::Identity { vendor_id: 0xB4D, product_code: 0x10402, revision: 1, serial: 1 };
    Emulator::new(id, Scaling::new(1000, 1.0, 1.0), NoPhysics)
}

const NAMES: [&str; 15] =
    ["NOP", "APRD", "APWR", "APRW", "FPRD", "FPWR", "FPRW", "BRD", "BWR", "BRW", "LRD", "LWR", "LRW", "ARMW", "FRMW"];

/// An SII image as word address → word, from a device's replies.
type Words = BTreeMap<u32, u16>;

/// SII reassembly: the address written to 0x0504 (FPWR 0x0502 with the read command, or
/// 0x0504 itself) and the data read from 0x0508 (4 or 8 bytes) of station `station`.
struct SiiReads {
    addr: Option<u32>,
    words: Words,
}

impl SiiReads {
    fn new() -> Self {
        SiiReads { addr: None, words: Words::new() }
    }
    /// `req`: the master's datagram data; `rep`: the reply's.
    fn datagram(&mut self, c: u8, adp: u16, ado: u16, req: &[u8], rep: &[u8], wkc: u16) {
        if adp != STATION || wkc == 0 {
            return;
        }
        if c == cmd::FPWR && ado == 0x0502 && req.len() >= 6 {
            self.addr = Some(u32::from_le_bytes([req[2], req[3], req[4], req[5]]));
        } else if c == cmd::FPWR && ado == 0x0504 && req.len() >= 4 {
            self.addr = Some(u32::from_le_bytes([req[0], req[1], req[2], req[3]]));
        } else if c == cmd::FPRD && ado == 0x0508 {
            if let Some(a) = self.addr {
                for (i, w) in rep.chunks_exact(2).enumerate() {
                    self.words.insert(a + i as u32, u16::from_le_bytes([w[0], w[1]]));
                }
            }
        }
    }
}

/// The category chain from word 0x40: (type, word length, first word), and whether it ended
/// with 0xFFFF (false: the next header was not read: ethercrab stops walking when it has
/// found what it looks for).
fn categories(w: &Words) -> Result<(Vec<(u16, u16, u32)>, bool), String> {
    let mut a = 0x40u32;
    let mut v = Vec::new();
    loop {
        let Some(&kind) = w.get(&a) else { return Ok((v, false)) };
        if kind == 0xFFFF {
            return Ok((v, true));
        }
        let len = *w.get(&(a + 1)).ok_or(format!("no category length at word {:#x}", a + 1))?;
        v.push((kind, len, a + 2));
        a += 2 + len as u32;
        if v.len() > 64 {
            return Err("more than 64 categories".into());
        }
    }
}

fn bytes_of(w: &Words, start: u32, words: u16) -> Option<Vec<u8>> {
    (start..start + words as u32)
        .map(|a| w.get(&a).map(|x| x.to_le_bytes()))
        .collect::<Option<Vec<_>>>()
        .map(|v| v.concat())
}

/// The structural checks of one SII image; returns the category types present.
fn check_sii(who: &str, w: &Words, complete: bool) -> Vec<u16> {
    let word = |a: u32| *w.get(&a).unwrap_or_else(|| panic!("{who}: SII word {a:#x} was not read"));
    let vendor = word(0x08) as u32 | (word(0x09) as u32) << 16;
    assert_ne!(vendor, 0, "{who}: vendor id in words 0x08/0x09");
    let _product = word(0x0A) as u32 | (word(0x0B) as u32) << 16;
    assert_eq!(
        [word(0x18), word(0x19), word(0x1A), word(0x1B)],
        [sii::MBX_OUT_START, sii::MBX_SIZE, sii::MBX_IN_START, sii::MBX_SIZE],
        "{who}: standard mailbox words 0x18–0x1B"
    );
    assert_ne!(word(0x1C) & 0x0004, 0, "{who}: CoE in the mailbox protocols word 0x1C");
    let (cats, ended) = categories(w).unwrap_or_else(|e| panic!("{who}: {e}"));
    let types: Vec<u16> = cats.iter().map(|c| c.0).collect();
    assert!(ended || !complete, "{who}: the category chain ends with 0xFFFF");
    for t in [sii::cat::STRINGS, sii::cat::GENERAL, sii::cat::FMMU, sii::cat::SYNC_MANAGER] {
        assert!(types.contains(&t), "{who}: category {t} in {types:?}");
    }
    for &(kind, len, start) in &cats {
        let Some(b) = bytes_of(w, start, len) else { continue }; // not read by the master
        match kind {
            sii::cat::GENERAL => assert_eq!(len, 16, "{who}: general category words"),
            sii::cat::SYNC_MANAGER => {
                assert_eq!(len % 4, 0, "{who}: 8 bytes per SyncManager");
                let sm = |n: usize| {
                    let e = &b[8 * n..8 * n + 8];
                    (u16::from_le_bytes([e[0], e[1]]), u16::from_le_bytes([e[2], e[3]]), e[7])
                };
                assert_eq!(sm(0), (word(0x18), word(0x19), 1), "{who}: SM0 = mailbox out");
                assert_eq!(sm(1), (word(0x1A), word(0x1B), 2), "{who}: SM1 = mailbox in");
            }
            sii::cat::STRINGS => {
                let n = b[0] as usize;
                let mut o = 1;
                for _ in 0..n {
                    o += 1 + b[o] as usize;
                }
                assert!(o <= b.len(), "{who}: {n} strings fit the category ({o} of {} bytes)", b.len());
            }
            _ => {}
        }
    }
    types
}

/// One capture through the emulator; returns the comparison lines for the log.
fn compare(path: &std::path::Path) -> Vec<String> {
    let who = path.file_name().unwrap().to_string_lossy().to_string();
    let frames =
        ethercat_sim::testing::pcapng_frames(&std::fs::read(path).expect("read capture")).expect("parse pcapng");
    let pairs = pairs(&frames);
    assert!(pairs.len() > 300, "{who}: {} request/reply pairs", pairs.len());
    // Devices on the segment: the first BRD's working counter.
    let devices = pairs
        .iter()
        .find_map(|(_, r)| datagrams(r).into_iter().find(|d| d.1 == cmd::BRD).map(|d| d.5))
        .expect("a BRD in the capture");
    assert_eq!(devices, 2, "{who}: the EK1914 and the EL3004");

    let mut emu = emulator();
    let mut reply = [0u8; MAX_FRAME];
    // Per command type: (compared, equal).
    let mut wkc: BTreeMap<String, (u32, u32)> = BTreeMap::new();
    let mut mismatches = Vec::new();
    let (mut real_sii, mut emu_sii) = (SiiReads::new(), SiiReads::new());
    let mut pending_request: Option<(u16, u8)> = None;
    let mut mailbox_replies = 0;
    for (k, (req, real)) in pairs.iter().enumerate() {
        let fed = behind_first_subdevice(req);
        let n = emu.process(&fed, &mut reply);
        assert_eq!(n, fed.len(), "{who}: frame {k} answered");
        let (dq, dr, de) = (datagrams(req), datagrams(real), datagrams(&reply[..n]));
        assert_eq!((dq.len(), dr.len()), (de.len(), de.len()), "{who}: frame {k} datagram count");
        for ((q, r), e) in dq.iter().zip(&dr).zip(&de) {
            let (c, adp, ado, len) = (q.1, q.2, q.3, q.4);
            let name = NAMES.get(c as usize).copied().unwrap_or("?");
            let (rd, ed) = (&real[r.0 + 10..r.0 + 10 + len], &reply[e.0 + 10..e.0 + 10 + len]);
            let reqd = &req[q.0 + 10..q.0 + 10 + len];
            let expected = match c {
                cmd::FPRD | cmd::FPWR | cmd::FPRW if adp == STATION => Some((r.5, "to the EL3004")),
                cmd::FPRD | cmd::FPWR | cmd::FPRW | cmd::FRMW => Some((0, "to the coupler: 0")),
                cmd::APRD | cmd::APWR | cmd::APRW if adp == 0u16.wrapping_sub(POSITION) => Some((r.5, "to the EL3004")),
                cmd::APRD | cmd::APWR | cmd::APRW => Some((0, "to the coupler: 0")),
                cmd::BRD | cmd::BWR | cmd::BRW if r.5 % devices == 0 => Some((r.5 / devices, "broadcast: real / 2")),
                // Broadcasts only one of the two devices counted (a register the coupler has and
                // the EL3004 has not, or the reverse): not attributable.
                cmd::BRD | cmd::BWR | cmd::BRW => None,
                _ => None, // logical: the EL3004's process-data layout
            };
            if let Some((x, class)) = expected {
                let s = wkc.entry(format!("{name:<5} {class}")).or_default();
                s.0 += 1;
                if e.5 == x {
                    s.1 += 1;
                } else if mismatches.len() < 400 {
                    mismatches.push(format!(
                        "frame {k}: {name} adp {adp:#06x} ado {ado:#06x} len {len}: real {} (expected {x}), emulator {}",
                        r.5, e.5
                    ));
                }
            }
            real_sii.datagram(c, adp, ado, reqd, rd, r.5);
            emu_sii.datagram(c, adp, ado, reqd, ed, e.5);
            // Mailbox: a CoE request written to SM0, its reply read from SM1.
            if adp == STATION && c == cmd::FPWR && ado == sii::MBX_OUT_START && r.5 == 1 && reqd[5] & 0x0F == 3 {
                pending_request = Some((u16::from_le_bytes([reqd[9], reqd[10]]), reqd[11]));
            }
            if adp == STATION && c == cmd::FPRD && ado == sii::MBX_IN_START && r.5 == 1 && e.5 == 1 {
                if let Some((index, sub)) = pending_request.take() {
                    mailbox_replies += 1;
                    for (src, m) in [("EL3004", rd), ("emulator", ed)] {
                        let len_field = u16::from_le_bytes([m[0], m[1]]) as usize;
                        assert!(
                            (10..=sii::MBX_SIZE as usize - 6).contains(&len_field),
                            "{who} frame {k}: {src}'s mailbox length {len_field}"
                        );
                        assert_eq!(m[5] & 0x0F, 3, "{who} frame {k}: {src}'s mailbox type CoE");
                        assert!((1..=7).contains(&(m[5] >> 4)), "{who} frame {k}: {src}'s counter {}", m[5] >> 4);
                        // The same requests in the same order: the emulator's counter is the
                        // EL3004's (a SubDevice counts its replies 1..=7, wrapping past 0).
                        assert_eq!(
                            m[5] >> 4,
                            rd[5] >> 4,
                            "{who} frame {k}: {src}'s mailbox counter against the EL3004's"
                        );
                        let service = u16::from_le_bytes([m[6], m[7]]) >> 12;
                        let scs = m[8] >> 5;
                        assert!(
                            (service == 3 && matches!(scs, 2 | 3)) || (service == 2 && scs == 4),
                            "{who} frame {k}: {src}'s CoE service {service}, SDO command {scs}"
                        );
                        if m[8] & 0x02 != 0 || scs == 3 || scs == 4 {
                            assert_eq!(len_field, 10, "{who} frame {k}: {src}'s expedited/abort length");
                        }
                        assert_eq!(
                            (u16::from_le_bytes([m[9], m[10]]), m[11]),
                            (index, sub),
                            "{who} frame {k}: {src}'s SDO reply names the request's object"
                        );
                    }
                }
            }
        }
    }
    assert!(mismatches.is_empty(), "{who}: working counters differ:\n{}", mismatches.join("\n"));
    assert!(mailbox_replies >= 2, "{who}: {mailbox_replies} mailbox replies compared");

    // The emulator's whole SII through the same registers (station 0x1001 after the replay).
    let mut full = SiiReads::new();
    for a in (0..1024u32).step_by(4) {
        let mut w = [0u8; 6];
        w[0..2].copy_from_slice(&0x0100u16.to_le_bytes());
        w[2..6].copy_from_slice(&a.to_le_bytes());
        let f = ethercat_sim::testing::frame(cmd::FPWR, STATION, 0x0502, &w);
        emu.process(&f, &mut reply);
        let f = ethercat_sim::testing::frame(cmd::FPRD, STATION, 0x0508, &[0; 8]);
        assert_eq!(emu.process(&f, &mut reply), f.len());
        let d = &reply[26..34];
        assert_eq!(u16::from_le_bytes([reply[34], reply[35]]), 1, "SII data read counted");
        full.datagram(cmd::FPWR, STATION, 0x0502, &w, &[], 1);
        full.datagram(cmd::FPRD, STATION, 0x0508, &[], d, 1);
    }
    assert!(real_sii.words.len() >= 40, "{who}: {} SII words of the EL3004 read", real_sii.words.len());
    let real_types = check_sii(&format!("{who}: EL3004"), &real_sii.words, false);
    let emu_types = check_sii(&format!("{who}: emulator"), &full.words, true);
    // As far as ethercrab walked the EL3004's chain, the emulator's has the same categories in
    // the same order (the emulator's goes on with TxPDO/RxPDO; ethercrab stopped reading the EL3004's before).
    assert_eq!(
        real_types,
        emu_types[..real_types.len().min(emu_types.len())],
        "{who}: the same categories in the same order"
    );
    assert_eq!(
        emu_sii.words.keys().collect::<Vec<_>>(),
        real_sii.words.keys().collect::<Vec<_>>(),
        "the emulator answered the captured SII reads at the same addresses"
    );

    let mut lines = vec![format!("{who}: {} request/reply pairs, {devices} devices", pairs.len())];
    for (name, (n, eq)) in &wkc {
        lines.push(format!("  {name:<30} working counters compared {n:>4}, equal {eq:>4}"));
    }
    lines.push(format!(
        "  SII: {} words of the EL3004 read by ethercrab; categories EL3004 {real_types:?} (as far as read), emulator {emu_types:?}",
        real_sii.words.len()
    ));
    lines.push(format!("  mailbox replies compared: {mailbox_replies}"));
    lines
}

#[test]
fn the_emulator_answers_ethercrabs_captured_start_up_like_the_el3004() {
    for name in CAPTURES {
        let p = capture(name);
        assert!(p.is_file(), "the pinned capture {} is missing (tests/captures/README.md)", p.display());
        for l in compare(&p) {
            println!("{l}");
        }
    }
}

//! Frame-level tests of the emulator: datagrams and working counters, the SII, the AL state
//! machine, the mailbox, the watchdog and fault injection.

use super::*;
use esc::{al_code, cmd, reg};

const MASTER: [u8; 6] = [0x10, 0x10, 0x10, 0x10, 0x10, 0x10];

fn emu() -> Emulator<NoPhysics> {
    let id = sii::Identity { vendor_id: 0xB4D, product_code: 0x10402, revision: 1, serial: 7 };
    Emulator::new(id, Scaling::new(1000, 1.0, 1.0), NoPhysics)
}

/// One frame of one datagram; returns (reply data, wkc, adp after).
fn dg(e: &mut Emulator<NoPhysics>, command: u8, adp: u16, ado: u16, data: &[u8]) -> (Vec<u8>, u16, u16) {
    let mut f = vec![0xFFu8; 6];
    f.extend_from_slice(&MASTER);
    f.extend_from_slice(&ETHERTYPE.to_be_bytes());
    let pdu_len = 12 + data.len();
    f.extend_from_slice(&((pdu_len as u16) | 0x1000).to_le_bytes());
    f.extend_from_slice(&[command, 0x42]);
    f.extend_from_slice(&adp.to_le_bytes());
    f.extend_from_slice(&ado.to_le_bytes());
    f.extend_from_slice(&(data.len() as u16).to_le_bytes());
    f.extend_from_slice(&[0, 0]);
    f.extend_from_slice(data);
    f.extend_from_slice(&[0, 0]);
    while f.len() < 60 {
        f.push(0);
    }
    let mut r = vec![0u8; f.len()];
    let n = e.process(&f, &mut r);
    assert_eq!(n, f.len(), "a reply of the same length");
    assert_eq!(&r[6..12], &[0x12, 0x10, 0x10, 0x10, 0x10, 0x10], "locally-administered source MAC");
    assert_eq!(r[17], 0x42, "the index is echoed");
    let d = r[26..26 + data.len()].to_vec();
    let wkc = u16::from_le_bytes([r[26 + data.len()], r[27 + data.len()]]);
    (d, wkc, u16::from_le_bytes([r[18], r[19]]))
}

#[test]
fn broadcast_auto_increment_and_configured_addressing_count_one_device() {
    let mut e = emu();
    let (d, wkc, adp) = dg(&mut e, cmd::BRD, 0, reg::TYPE, &[0]);
    assert_eq!((d[0], wkc, adp), (0x04, 1, 1), "BRD: one device, ADP incremented");
    let (_, wkc, adp) = dg(&mut e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    assert_eq!((wkc, adp), (1, 1));
    assert_eq!(e.esc.station_address(), 0x1000);
    let (_, wkc, _) = dg(&mut e, cmd::APRD, 0xFFFF, reg::STATION_ADDRESS, &[0, 0]);
    assert_eq!(wkc, 0, "position −1 is not this device");
    let (d, wkc, _) = dg(&mut e, cmd::FPRD, 0x1000, reg::STATION_ADDRESS, &[0, 0]);
    assert_eq!((d.as_slice(), wkc), (&[0x00, 0x10][..], 1));
    let (_, wkc, _) = dg(&mut e, cmd::FPRD, 0x1001, reg::STATION_ADDRESS, &[0, 0]);
    assert_eq!(wkc, 0, "another station address");
    let (d, wkc, _) = dg(&mut e, cmd::FPRW, 0x1000, reg::STATION_ALIAS, &[0x34, 0x12]);
    assert_eq!((d.as_slice(), wkc), (&[0, 0][..], 3), "RW: old value, wkc 3");
    let (d, wkc, _) = dg(&mut e, cmd::FRMW, 0x1000, reg::STATION_ALIAS, &[0, 0]);
    assert_eq!((d.as_slice(), wkc), (&[0x34, 0x12][..], 1));
    let (d, _, _) = dg(&mut e, cmd::BRD, 0, reg::FEATURES, &[0, 0]);
    assert_eq!(u16::from_le_bytes([d[0], d[1]]) & 0x0004, 0, "DC not supported");
    // Read-only registers keep their value.
    dg(&mut e, cmd::BWR, 0, reg::TYPE, &[0x99]);
    assert_eq!(dg(&mut e, cmd::BRD, 0, reg::TYPE, &[0]).0[0], 0x04);
}

fn sii_read(e: &mut Emulator<NoPhysics>, word: u16) -> [u8; 8] {
    let mut req = [0u8; 6];
    req[0..2].copy_from_slice(&0x0100u16.to_le_bytes());
    req[2..6].copy_from_slice(&(word as u32).to_le_bytes());
    assert_eq!(dg(e, cmd::FPWR, 0x1000, reg::SII_CONTROL, &req).1, 1);
    let (c, _, _) = dg(e, cmd::FPRD, 0x1000, reg::SII_CONTROL, &[0, 0]);
    assert_eq!(u16::from_le_bytes([c[0], c[1]]) & 0x8000, 0, "not busy");
    assert_ne!(u16::from_le_bytes([c[0], c[1]]) & 0x0040, 0, "8-byte reads");
    dg(e, cmd::FPRD, 0x1000, reg::SII_DATA, &[0; 8]).0.try_into().unwrap()
}

#[test]
fn the_sii_holds_identity_mailbox_and_categories() {
    let mut e = emu();
    dg(&mut e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    let w = sii_read(&mut e, 0x08);
    assert_eq!(u32::from_le_bytes(w[0..4].try_into().unwrap()), 0xB4D);
    assert_eq!(u32::from_le_bytes(w[4..8].try_into().unwrap()), 0x10402);
    let w = sii_read(&mut e, 0x18);
    let words: Vec<u16> = (0..4).map(|i| u16::from_le_bytes([w[2 * i], w[2 * i + 1]])).collect();
    assert_eq!(words, [sii::MBX_OUT_START, sii::MBX_SIZE, sii::MBX_IN_START, sii::MBX_SIZE]);
    assert_eq!(u16::from_le_bytes(sii_read(&mut e, 0x1C)[0..2].try_into().unwrap()), 0x0004, "CoE");
    let w = sii_read(&mut e, 0x00);
    assert_eq!(sii::crc8(&e.esc.eeprom[0..14]), e.esc.eeprom[14]);
    assert_eq!(w[0], 0x08);
    // The categories: strings first, then general, FMMU, SyncManager, end.
    let mut word = 0x40u16;
    let mut kinds = Vec::new();
    loop {
        let h = sii_read(&mut e, word);
        let (kind, len) = (u16::from_le_bytes([h[0], h[1]]), u16::from_le_bytes([h[2], h[3]]));
        kinds.push(kind);
        if kind == sii::cat::END {
            break;
        }
        word += 2 + len;
    }
    assert_eq!(kinds, [10, 30, 40, 41, 50, 51, 0xFFFF]);
}

/// The TxPDO (50) and RxPDO (51) categories describe the default mapping (ETG.2010): SOEM maps
/// from them when it does not read the CoE assignment.
#[test]
fn the_sii_pdo_categories_match_the_default_mapping() {
    let mut e = emu();
    dg(&mut e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    let mut word = 0x40u16;
    let mut found = Vec::new();
    loop {
        let h = sii_read(&mut e, word);
        let (kind, len) = (u16::from_le_bytes([h[0], h[1]]), u16::from_le_bytes([h[2], h[3]]));
        if kind == sii::cat::END {
            break;
        }
        if kind == sii::cat::TXPDO || kind == sii::cat::RXPDO {
            let mut b = Vec::new();
            for w in (word + 2..word + 2 + len).step_by(4) {
                b.extend_from_slice(&sii_read(&mut e, w));
            }
            b.truncate(2 * len as usize);
            let (index, n, sm) = (u16::from_le_bytes([b[0], b[1]]), b[2] as usize, b[3]);
            assert_eq!(b.len(), 8 + 8 * n, "category {kind}: header and {n} entries");
            let entries: Vec<u32> = (0..n)
                .map(|i| {
                    let x = &b[8 + 8 * i..16 + 8 * i];
                    (u16::from_le_bytes([x[0], x[1]]) as u32) << 16 | (x[2] as u32) << 8 | x[5] as u32
                })
                .collect();
            found.push((kind, index, sm, entries));
        }
        word += 2 + len;
    }
    // Statusword, mode display, position, velocity, torque → SM3; controlword, mode, target torque → SM2.
    assert_eq!(
        found,
        [
            (50, 0x1A00, 3, vec![0x6041_0010, 0x6061_0008, 0x6064_0020, 0x606C_0020, 0x6077_0010]),
            (51, 0x1600, 2, vec![0x6040_0010, 0x6060_0008, 0x6071_0010]),
        ]
    );
}

fn sm(e: &mut Emulator<NoPhysics>, n: u16, start: u16, len: u16, control: u8) {
    let mut b = [0u8; 8];
    b[0..2].copy_from_slice(&start.to_le_bytes());
    b[2..4].copy_from_slice(&len.to_le_bytes());
    b[4] = control;
    b[6] = 1;
    assert_eq!(dg(e, cmd::FPWR, 0x1000, reg::SM0 + 8 * n, &b).1, 1);
}

fn al_request(e: &mut Emulator<NoPhysics>, s: u8) -> (u8, u16) {
    dg(e, cmd::FPWR, 0x1000, reg::AL_CONTROL, &[s, 0]);
    let (d, _, _) = dg(e, cmd::FPRD, 0x1000, reg::AL_STATUS, &[0; 6]);
    (d[0], u16::from_le_bytes([d[4], d[5]]))
}

fn fmmu(e: &mut Emulator<NoPhysics>, n: u16, logical: u32, len: u16, phys: u16, kind: u8) {
    let mut b = [0u8; 16];
    b[0..4].copy_from_slice(&logical.to_le_bytes());
    b[4..6].copy_from_slice(&len.to_le_bytes());
    b[7] = 7;
    b[8..10].copy_from_slice(&phys.to_le_bytes());
    b[11] = kind;
    b[12] = 1;
    dg(e, cmd::FPWR, 0x1000, reg::FMMU0 + 16 * n, &b);
}

fn sdo(e: &mut Emulator<NoPhysics>, body: [u8; 8]) -> [u8; 8] {
    let mut m = [0u8; sii::MBX_SIZE as usize];
    m[0..2].copy_from_slice(&10u16.to_le_bytes());
    m[5] = coe::mbx::TYPE_COE | 0x10;
    m[6..8].copy_from_slice(&(2u16 << 12).to_le_bytes());
    m[8..16].copy_from_slice(&body);
    dg(e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m);
    let (st, _, _) = dg(e, cmd::FPRD, 0x1000, reg::SM0 + 8 + 5, &[0]);
    assert_ne!(st[0] & 0x08, 0, "the reply is in the mailbox");
    let (r, _, _) = dg(e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; sii::MBX_SIZE as usize]);
    let (st, _, _) = dg(e, cmd::FPRD, 0x1000, reg::SM0 + 8 + 5, &[0]);
    assert_eq!(st[0] & 0x08, 0, "reading it empties the mailbox");
    assert_eq!(r[5] & 0x0F, coe::mbx::TYPE_COE);
    r[8..16].try_into().unwrap()
}

fn to_preop(e: &mut Emulator<NoPhysics>) {
    dg(e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    assert_eq!(al_request(e, al::PREOP), (al::INIT | al::ERROR, al_code::INVALID_MAILBOX_CONFIG));
    assert_eq!(al_request(e, al::INIT | 0x10).0, al::INIT, "acknowledged");
    sm(e, 0, sii::MBX_OUT_START, sii::MBX_SIZE, 0x26);
    sm(e, 1, sii::MBX_IN_START, sii::MBX_SIZE, 0x22);
    assert_eq!(al_request(e, al::PREOP), (al::PREOP, 0));
}

#[test]
fn the_al_state_machine_checks_the_syncmanagers() {
    let mut e = emu();
    to_preop(&mut e);
    assert_eq!(al_request(&mut e, al::OP).0, al::PREOP | al::ERROR, "PRE-OP → OP is no transition");
    assert_eq!(e.esc.al_code(), al_code::INVALID_STATE_CHANGE);
    al_request(&mut e, al::PREOP | 0x10);
    // SAFE-OP needs SM2/SM3 of the mapped sizes (5 and 13 bytes).
    assert_eq!(al_request(&mut e, al::SAFEOP), (al::PREOP | al::ERROR, al_code::INVALID_OUTPUT_CONFIG));
    al_request(&mut e, al::PREOP | 0x10);
    sm(&mut e, 2, sii::OUTPUTS_START, 5, 0x64);
    sm(&mut e, 3, sii::INPUTS_START, 12, 0x20);
    assert_eq!(al_request(&mut e, al::SAFEOP).1, al_code::INVALID_INPUT_CONFIG);
    al_request(&mut e, al::PREOP | 0x10);
    sm(&mut e, 3, sii::INPUTS_START, 13, 0x20);
    assert_eq!(al_request(&mut e, al::SAFEOP), (al::SAFEOP, 0));
    assert_eq!(al_request(&mut e, al::OP), (al::OP, 0));
    assert_eq!(al_request(&mut e, al::BOOT).1, al_code::BOOTSTRAP_UNSUPPORTED);
}

#[test]
fn sdo_upload_download_and_abort_codes() {
    let mut e = emu();
    to_preop(&mut e);
    // Upload 0x1018:01 (vendor id): expedited, 4 bytes.
    let r = sdo(&mut e, [0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]);
    assert_eq!(r[0], 0x43);
    assert_eq!(u32::from_le_bytes(r[4..8].try_into().unwrap()), 0xB4D);
    // 0x6061 is one byte: 0x4F.
    assert_eq!(sdo(&mut e, [0x40, 0x61, 0x60, 0, 0, 0, 0, 0])[0], 0x4F);
    // 0x1C32:04: SM-synchronous and free run, no DC.
    let r = sdo(&mut e, [0x40, 0x32, 0x1C, 0x04, 0, 0, 0, 0]);
    assert_eq!(u16::from_le_bytes([r[4], r[5]]) & 0x000C, 0);
    // Expedited download of 0x6060 = 10 (1 byte: 0x2F).
    let r = sdo(&mut e, [0x2F, 0x60, 0x60, 0, 10, 0, 0, 0]);
    assert_eq!(r[0], 0x60);
    assert_eq!(e.drive.mode_display(), backdrive_cia402::mode::CST);
    let code = |r: [u8; 8]| {
        assert_eq!(r[0], 0x80, "abort");
        u32::from_le_bytes(r[4..8].try_into().unwrap())
    };
    assert_eq!(code(sdo(&mut e, [0x40, 0x34, 0x12, 0, 0, 0, 0, 0])), coe::abort::NO_OBJECT);
    assert_eq!(code(sdo(&mut e, [0x40, 0x18, 0x10, 9, 0, 0, 0, 0])), coe::abort::NO_SUBINDEX);
    assert_eq!(code(sdo(&mut e, [0x23, 0x41, 0x60, 0, 0, 0, 0, 0])), coe::abort::READ_ONLY);
    assert_eq!(code(sdo(&mut e, [0x23, 0x60, 0x60, 0, 0, 0, 0, 0])), coe::abort::LENGTH);
    // Mapping a non-mappable object.
    assert_eq!(code(sdo(&mut e, [0x23, 0x00, 0x16, 1, 0x20, 0x00, 0x76, 0x60])), coe::abort::NOT_MAPPABLE);
}

/// The PDO mapping written through SDO (as the back-end configures it) is what the process
/// image carries; the SyncManagers must then match the new size.
#[test]
fn pdo_mapping_through_sdo_round_trips_into_the_process_image() {
    let mut e = emu();
    to_preop(&mut e);
    // TxPDO: statusword, mode display, position, velocity, torque, joint torque 0x2001 (17 B).
    assert_eq!(sdo(&mut e, [0x2F, 0x13, 0x1C, 0, 0, 0, 0, 0])[0], 0x60);
    assert_eq!(sdo(&mut e, [0x2F, 0x00, 0x1A, 0, 0, 0, 0, 0])[0], 0x60);
    for (i, m) in coe::TXPDO.iter().chain([&0x2001_0020u32]).enumerate() {
        let mut b = [0x23, 0x00, 0x1A, i as u8 + 1, 0, 0, 0, 0];
        b[4..8].copy_from_slice(&m.to_le_bytes());
        assert_eq!(sdo(&mut e, b)[0], 0x60, "entry {i}");
    }
    assert_eq!(sdo(&mut e, [0x2F, 0x00, 0x1A, 0, 6, 0, 0, 0])[0], 0x60);
    assert_eq!(sdo(&mut e, [0x2F, 0x13, 0x1C, 0, 1, 0, 0, 0])[0], 0x60);
    // Read it back.
    for (i, m) in coe::TXPDO.iter().chain([&0x2001_0020u32]).enumerate() {
        let r = sdo(&mut e, [0x40, 0x00, 0x1A, i as u8 + 1, 0, 0, 0, 0]);
        assert_eq!(u32::from_le_bytes(r[4..8].try_into().unwrap()), *m);
    }
    assert_eq!(e.od.pdo_bytes(obj::SM3_ASSIGN), 17);
    sm(&mut e, 2, sii::OUTPUTS_START, 5, 0x64);
    sm(&mut e, 3, sii::INPUTS_START, 13, 0x20);
    assert_eq!(al_request(&mut e, al::SAFEOP).1, al_code::INVALID_INPUT_CONFIG, "13 B no longer matches");
    al_request(&mut e, al::PREOP | 0x10);
    sm(&mut e, 3, sii::INPUTS_START, 17, 0x20);
    assert_eq!(al_request(&mut e, al::SAFEOP).0, al::SAFEOP);
    // Not writable outside PRE-OP.
    let r = sdo(&mut e, [0x2F, 0x00, 0x1A, 0, 1, 0, 0, 0]);
    assert_eq!((r[0], u32::from_le_bytes(r[4..8].try_into().unwrap())), (0x80, coe::abort::STATE));
}

/// Cyclic LRW in OP through two FMMUs: WKC 3 (read + write), the drive follows the
/// controlword; the SM watchdog drops to SAFE-OP when the frames stop.
#[test]
fn cyclic_lrw_wkc_enable_and_watchdog() {
    let mut e = emu();
    to_preop(&mut e);
    sdo(&mut e, [0x2F, 0x60, 0x60, 0, 10, 0, 0, 0]);
    sm(&mut e, 2, sii::OUTPUTS_START, 5, 0x64);
    sm(&mut e, 3, sii::INPUTS_START, 13, 0x20);
    fmmu(&mut e, 0, 0x0, 5, sii::OUTPUTS_START, 2);
    fmmu(&mut e, 1, 0x5, 13, sii::INPUTS_START, 1);
    al_request(&mut e, al::SAFEOP);
    let lrw = |e: &mut Emulator<NoPhysics>, cw: u16, torque: i16| {
        let mut d = [0u8; 18];
        d[0..2].copy_from_slice(&cw.to_le_bytes());
        d[2] = 10;
        d[3..5].copy_from_slice(&torque.to_le_bytes());
        let (r, wkc, _) = dg(e, cmd::LRW, 0, 0, &d);
        (u16::from_le_bytes([r[5], r[6]]), wkc)
    };
    assert_eq!(lrw(&mut e, 0x06, 0).1, 1, "SAFE-OP: inputs read, outputs neither taken nor counted");
    assert_eq!(e.drive.state(), backdrive_cia402::State::SwitchOnDisabled, "outputs not taken in SAFE-OP");
    assert_eq!(al_request(&mut e, al::OP).0, al::OP);
    let mut t = 0;
    for c in [0x06, 0x07, 0x0F] {
        assert_eq!(lrw(&mut e, c, 0).1, 3);
        t += 500_000;
        e.step(0, t);
    }
    let (sw, _) = lrw(&mut e, 0x0F, 250);
    assert_eq!(backdrive_cia402::State::from_statusword(sw), backdrive_cia402::State::OperationEnabled);
    assert!((e.applied_torque_nm() - 0.25).abs() < 1e-12);
    // LRD alone counts 1, LWR alone 1.
    assert_eq!(dg(&mut e, cmd::LRD, 0, 0, &[0; 18]).1, 1);
    assert_eq!(dg(&mut e, cmd::LWR, 0, 0, &[0x0F, 0, 10, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]).1, 1);
    // Frames stop: after 100 ms the watchdog drops to SAFE-OP and the drive out of operation.
    e.step(1, t + 50_000_000);
    assert_eq!(e.esc.al_state(), al::OP);
    e.step(2, t + 101_000_000);
    assert_eq!(e.esc.al_state(), al::SAFEOP);
    assert_eq!(e.esc.al_code(), al_code::SM_WATCHDOG);
    assert!(!e.drive.torque_enabled());
    assert_eq!(e.applied_torque_nm(), 0.0);
    assert_eq!(e.esc.watchdog_trips, 1);
}

#[test]
fn fault_injection_drops_delays_and_miscounts() {
    let mut e = emu();
    e.inject.drop_frames = 1;
    let f = {
        let mut f = vec![0xFFu8; 6];
        f.extend_from_slice(&MASTER);
        f.extend_from_slice(&ETHERTYPE.to_be_bytes());
        f.extend_from_slice(&(13u16 | 0x1000).to_le_bytes());
        f.extend_from_slice(&[cmd::BRD, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]);
        f.resize(60, 0);
        f
    };
    let mut r = [0u8; 64];
    assert_eq!(e.process(&f, &mut r), 0, "dropped");
    e.inject.late_frames = 1;
    assert_eq!(e.process(&f, &mut r), 0, "held back");
    assert_eq!(e.take_late(&mut r), 60, "and delivered late");
    e.inject.wrong_wkc_frames = 1;
    // Non-logical datagrams keep their count; a logical one is off by one.
    assert_eq!(dg(&mut e, cmd::BRD, 0, 0, &[0]).1, 1);
    assert_eq!(dg(&mut e, cmd::LRD, 0, 0, &[0]).1, 0xFFFF, "no FMMU: 0, off by one");
    assert_eq!((e.stats.dropped, e.stats.late, e.stats.wrong_wkc), (1, 1, 1));
    e.inject.drive_fault = Some(0x2310);
    dg(&mut e, cmd::BRD, 0, 0, &[0]);
    assert_eq!(e.drive.state(), backdrive_cia402::State::FaultReactionActive);
}

#[test]
fn registers_of_absent_fmmus_syncmanagers_and_dc_are_not_counted() {
    let mut e = emu();
    dg(&mut e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    let (d, _, _) = dg(&mut e, cmd::FPRD, 0x1000, reg::FMMU_COUNT, &[0, 0]);
    assert_eq!(d, [8, 8], "8 FMMUs, 8 SyncManagers");
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, 0x0670, &[0; 16]).1, 1, "FMMU 7 exists");
    assert_eq!(dg(&mut e, cmd::BWR, 0, 0x0680, &[0; 16]).1, 0, "FMMU 8 does not");
    assert_eq!(dg(&mut e, cmd::BWR, 0, 0x0840, &[0; 8]).1, 0, "SM 8 does not");
    assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, 0x0918, &[0; 8]).1, 0, "no DC registers");
    assert_eq!(
        dg(&mut e, cmd::FPRD, 0x1000, 0x08F8, &[0; 16]).1,
        1,
        "a read that reaches implemented registers counts"
    );
}

/// A mailbox request of `size` bytes (`body` after the mailbox header, `kind`: mailbox type)
/// written to SM0 at `out`; the reply read from SM1 at `inp` (`in_len` bytes).
fn mailbox(
    e: &mut Emulator<NoPhysics>,
    out: u16,
    size: usize,
    kind: u8,
    body: &[u8],
    inp: u16,
    in_len: usize,
) -> Vec<u8> {
    let mut m = vec![0u8; size];
    m[0..2].copy_from_slice(&(body.len() as u16).to_le_bytes());
    m[5] = kind | 0x10;
    m[6..6 + body.len()].copy_from_slice(body);
    assert_eq!(dg(e, cmd::FPWR, 0x1000, out, &m).1, 1, "the request is taken");
    let (r, wkc, _) = dg(e, cmd::FPRD, 0x1000, inp, &vec![0; in_len]);
    assert_eq!(wkc, 1, "a reply is in the mailbox");
    r
}

fn coe_sdo(body: [u8; 8]) -> Vec<u8> {
    let mut b = (2u16 << 12).to_le_bytes().to_vec();
    b.extend_from_slice(&body);
    b
}

/// SOEM's `amend_mbx('out', 0x1000, 64)` in PRE-OP: the mailbox the master configured is the
/// one served (before: a panic, `copy_from_slice` 64 vs 128, and the process exited 134).
#[test]
fn a_mailbox_moved_and_resized_in_pre_op_serves_sdos() {
    let mut e = emu();
    to_preop(&mut e);
    sm(&mut e, 0, 0x1000, 64, 0x26);
    assert_eq!(e.esc.al_state(), al::PREOP, "a valid mailbox: PRE-OP stays");
    let r = mailbox(&mut e, 0x1000, 64, 3, &coe_sdo([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]), sii::MBX_IN_START, 128);
    assert_eq!((r[8], u32::from_le_bytes(r[12..16].try_into().unwrap())), (0x43, 0xB4D));
    // Both moved elsewhere in the process RAM and shrunk to the smallest size.
    sm(&mut e, 1, 0x2F00, 34, 0x22);
    sm(&mut e, 0, 0x2E00, 34, 0x26);
    let r = mailbox(&mut e, 0x2E00, 34, 3, &coe_sdo([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]), 0x2F00, 34);
    assert_eq!(u32::from_le_bytes(r[12..16].try_into().unwrap()), backdrive_cia402::DEVICE_TYPE_SERVO);
}

/// A mailbox outside the process RAM, overlapping, or of a size outside 34..=512 is refused:
/// AL status code 0x0016 at INIT → PRE-OP, and back to INIT with 0x0016 when written in PRE-OP.
#[test]
fn an_invalid_mailbox_configuration_is_refused_with_0x0016() {
    for (n, start, len) in
        [(0u16, 0xFFF0u16, 128u16), (0, 0x1000, 0xFFFF), (1, 0x1040, 128), (1, 0x2FC0, 128), (0, 0x1000, 16)]
    {
        let mut e = emu();
        to_preop(&mut e);
        sm(&mut e, n, start, len, if n == 0 { 0x26 } else { 0x22 });
        assert_eq!(
            (e.esc.al_state(), e.esc.al_code()),
            (al::INIT, al_code::INVALID_MAILBOX_CONFIG),
            "SM{n} at {start:#06x}+{len} in PRE-OP"
        );
        // No mailbox runs: a request is not served (and nothing panics).
        let m = testing::sdo_mailbox([0x40, 0x18, 0x10, 1, 0, 0, 0, 0], 128);
        dg(&mut e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m);
        assert_eq!(e.stats.sdo_requests, 0);
        al_request(&mut e, al::INIT | 0x10);
        assert_eq!(al_request(&mut e, al::PREOP), (al::INIT | al::ERROR, al_code::INVALID_MAILBOX_CONFIG));
    }
}

/// The mailbox's SyncManager rules: SM1 read while empty and SM0 written while it holds a
/// request are refused (working counter 0); a request written while the last reply is unread
/// waits in SM0 and is answered once SM1 is read.
#[test]
fn the_mailbox_refuses_reads_when_empty_and_writes_when_full() {
    let mut e = emu();
    to_preop(&mut e);
    assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 128]).1, 0, "SM1 empty");
    let req = |sub: u8| testing::sdo_mailbox([0x40, 0x18, 0x10, sub, 0, 0, 0, 0], 128);
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &req(1)).1, 1);
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &req(2)).1, 1, "waits in SM0");
    let (st, _, _) = dg(&mut e, cmd::FPRD, 0x1000, reg::SM0 + 5, &[0]);
    assert_ne!(st[0] & 0x08, 0, "SM0 full");
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &req(3)).1, 0, "SM0 full: refused");
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, sii::MBX_IN_START, &[0; 8]).1, 0, "SM1 is not the master's to write");
    let (r, wkc, _) = dg(&mut e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 128]);
    assert_eq!((wkc, r[11], u32::from_le_bytes(r[12..16].try_into().unwrap())), (1, 1, 0xB4D));
    let (r, wkc, _) = dg(&mut e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 128]);
    assert_eq!((wkc, r[11], u32::from_le_bytes(r[12..16].try_into().unwrap())), (1, 2, 0x10402), "the second");
    assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 128]).1, 0, "the third was refused");
}

/// Register 0x0006 declares 8 KiB of process RAM from 0x1000: all of it stores, nothing beyond
/// answers.
#[test]
fn process_ram_is_the_8_kib_register_0x0006_declares() {
    let mut e = emu();
    dg(&mut e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, reg::RAM_SIZE, &[0]).0[0], 8);
    for a in [0x1200u16, 0x2800, 0x2FFE] {
        assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, a, &[0xA5, 0x5A]).1, 1, "{a:#06x}");
        assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, a, &[0, 0]), (vec![0xA5, 0x5A], 1, 0x1000), "{a:#06x} reads back");
    }
    assert_eq!(dg(&mut e, cmd::FPWR, 0x1000, 0x3000, &[1, 2]).1, 0, "beyond the RAM");
    assert_eq!(dg(&mut e, cmd::FPRD, 0x1000, 0xFFF0, &[0; 16]).1, 0);
    assert_eq!(dg(&mut e, cmd::BRD, 0, 0x2FFF, &[0, 0]).0, vec![0x5A, 0], "the part beyond reads 0");
}

fn abort_code(r: [u8; 8]) -> u32 {
    assert_eq!(r[0], 0x80, "abort");
    u32::from_le_bytes(r[4..8].try_into().unwrap())
}

/// The objects a standard master reads: 0x1C00 (SM communication types 1, 2, 3, 4), 0x1001,
/// 0x1008–0x100A, 0x10F1, 0x6072, 0x6080.
#[test]
fn the_objects_a_standard_master_reads_are_there() {
    let mut e = emu();
    to_preop(&mut e);
    let u = |e: &mut Emulator<NoPhysics>, index: u16, sub: u8| {
        let r = sdo(e, [0x40, index as u8, (index >> 8) as u8, sub, 0, 0, 0, 0]);
        assert_eq!(r[0] & 0xE3, 0x43, "{index:#06x}:{sub} expedited upload: {r:02x?}");
        u32::from_le_bytes(r[4..8].try_into().unwrap())
    };
    let types: Vec<u32> = (0..=4).map(|s| u(&mut e, 0x1C00, s)).collect();
    assert_eq!(types, [4, 1, 2, 3, 4]);
    assert_eq!(u(&mut e, 0x1001, 0), 0, "error register: no error");
    assert_eq!(u(&mut e, 0x10F1, 0), 2);
    u(&mut e, 0x10F1, 1);
    u(&mut e, 0x10F1, 2);
    assert_eq!(u(&mut e, 0x6072, 0), 0x7FFF, "max torque: the whole range of 0x6071");
    u(&mut e, 0x6080, 0);
    // The device name: a normal (not expedited) upload, 20 bytes in one mailbox.
    let r = mailbox(
        &mut e,
        sii::MBX_OUT_START,
        128,
        3,
        &coe_sdo([0x40, 0x08, 0x10, 0, 0, 0, 0, 0]),
        sii::MBX_IN_START,
        128,
    );
    let n = u32::from_le_bytes(r[12..16].try_into().unwrap()) as usize;
    assert_eq!((r[8], n), (0x41, sii::DEVICE_NAME.len()));
    assert_eq!(&r[16..16 + n], sii::DEVICE_NAME.as_bytes());
    assert_eq!(u16::from_le_bytes([r[0], r[1]]) as usize, 10 + n);
    for index in [0x1009u16, 0x100A] {
        let r = mailbox(
            &mut e,
            sii::MBX_OUT_START,
            128,
            3,
            &coe_sdo([0x40, index as u8, 0x10, 0, 0, 0, 0, 0]),
            sii::MBX_IN_START,
            128,
        );
        assert_eq!(r[8] >> 5, 2, "{index:#06x}: an upload response");
    }
    // 0x1001 follows a drive fault.
    e.inject.drive_fault = Some(0x2310);
    dg(&mut e, cmd::BRD, 0, 0, &[0]);
    assert_eq!(u(&mut e, 0x1001, 0) & 1, 1, "generic error");
}

/// Complete access (not announced in the SII) is refused with 0x06010000, a mode other than CST
/// with 0x06090030 (0x6061 keeps showing what the drive does).
#[test]
fn complete_access_and_unsupported_modes_are_refused_with_their_abort_codes() {
    let mut e = emu();
    to_preop(&mut e);
    assert_eq!(abort_code(sdo(&mut e, [0x50, 0x18, 0x10, 0, 0, 0, 0, 0])), 0x0601_0000, "CA upload");
    assert_eq!(abort_code(sdo(&mut e, [0x31, 0x12, 0x1C, 0, 2, 0, 0, 0])), 0x0601_0000, "CA download");
    assert_eq!(sdo(&mut e, [0x2F, 0x60, 0x60, 0, 10, 0, 0, 0])[0], 0x60, "CST accepted");
    for m in [8u8, 9, 1, 0xFF] {
        assert_eq!(abort_code(sdo(&mut e, [0x2F, 0x60, 0x60, 0, m, 0, 0, 0])), 0x0609_0030, "mode {m}");
    }
    assert_eq!(sdo(&mut e, [0x40, 0x61, 0x60, 0, 0, 0, 0, 0])[4], 10, "0x6061 still CST");
}

fn info(e: &mut Emulator<NoPhysics>, body: &[u8], in_len: usize) -> Vec<u8> {
    let mut b = (8u16 << 12).to_le_bytes().to_vec();
    b.extend_from_slice(body);
    mailbox(e, sii::MBX_OUT_START, 128, 3, &b, sii::MBX_IN_START, in_len)
}

/// SDO information (ETG.1000.6 §5.6.3): the OD list in fragments through a 64-byte mailbox,
/// object and entry descriptions, the SDO information error.
#[test]
fn sdo_information_lists_and_describes_the_dictionary() {
    let mut e = emu();
    to_preop(&mut e);
    sm(&mut e, 1, sii::MBX_IN_START, 64, 0x22);
    let r = info(&mut e, &[0x01, 0, 0, 0, 0x01, 0x00], 64);
    let mut indices = Vec::new();
    let mut r = r;
    let mut fragments = 0;
    loop {
        assert_eq!(r[5] & 0x0F, 3, "CoE");
        assert_eq!(u16::from_le_bytes([r[6], r[7]]) >> 12, 8, "SDO information");
        assert_eq!(r[8] & 0x7F, 0x02, "OD list response");
        let len = u16::from_le_bytes([r[0], r[1]]) as usize;
        let left = u16::from_le_bytes([r[10], r[11]]);
        assert_eq!(r[8] & 0x80 != 0, left > 0, "incomplete while fragments are left");
        let from = if fragments == 0 { 14 } else { 12 };
        if fragments == 0 {
            assert_eq!(u16::from_le_bytes([r[12], r[13]]), 1, "list type: all objects");
        }
        indices.extend(r[from..6 + len].chunks(2).map(|c| u16::from_le_bytes([c[0], c[1]])));
        fragments += 1;
        if left == 0 {
            break;
        }
        let (next, wkc, _) = dg(&mut e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; 64]);
        assert_eq!(wkc, 1, "the next fragment is in the mailbox once the last was read");
        r = next;
    }
    assert!(fragments > 1, "{fragments} fragments");
    let mut all: Vec<u16> = e.od.entries.iter().map(|x| x.index).collect();
    all.dedup();
    assert_eq!(indices, all);
    for i in [0x1000, 0x1001, 0x1008, 0x1009, 0x100A, 0x1018, 0x10F1, 0x1C00, 0x6060, 0x6072, 0x6080] {
        assert!(indices.contains(&i), "{i:#06x} listed");
    }
    // Object description of 0x1018: RECORD, highest sub-index 4, its name.
    sm(&mut e, 1, sii::MBX_IN_START, 128, 0x22);
    let r = info(&mut e, &[0x03, 0, 0, 0, 0x18, 0x10], 128);
    let len = u16::from_le_bytes([r[0], r[1]]) as usize;
    assert_eq!((r[8], u16::from_le_bytes([r[12], r[13]]), r[16], r[17]), (0x04, 0x1018, 4, 9));
    assert_eq!(&r[18..6 + len], b"Identity");
    // Entry description of 0x6064:00: INTEGER32, 32 bits, read-only and TxPDO-mappable.
    let r = info(&mut e, &[0x05, 0, 0, 0, 0x64, 0x60, 0, 0], 128);
    let f = |i: usize| u16::from_le_bytes([r[i], r[i + 1]]);
    assert_eq!((r[8], f(12), r[14], f(16), f(18), f(20)), (0x06, 0x6064, 0, 0x0004, 32, 0x87));
    // Unknown object, sub-index and opcode: the SDO information error with the abort code.
    for (body, code) in [
        (&[0x03u8, 0, 0, 0, 0x34, 0x12][..], 0x0602_0000u32),
        (&[0x05, 0, 0, 0, 0x18, 0x10, 9, 0][..], 0x0609_0011),
        (&[0x09, 0, 0, 0, 0, 0][..], 0x0504_0001),
    ] {
        let r = info(&mut e, body, 128);
        assert_eq!((r[8], u32::from_le_bytes(r[12..16].try_into().unwrap())), (0x07, code), "{body:02x?}");
    }
}

/// A mailbox protocol other than CoE (FoE, EoE, SoE, VoE, AoE) gets a mailbox error reply
/// (type 0, service 1, code 0x0002 "unsupported protocol"), a CoE service other than SDO and
/// SDO information 0x0004; the master does not wait out its timeout.
#[test]
fn an_unsupported_mailbox_protocol_gets_a_mailbox_error_reply() {
    let mut e = emu();
    to_preop(&mut e);
    for (kind, body, code) in [
        (4u8, vec![1, 0, 0, 0, 0, 0, b'f', b'w'], 0x0002u16), // FoE read request
        (2, vec![0; 8], 0x0002),
        (5, vec![0; 8], 0x0002),
        (0xF, vec![0; 8], 0x0002),
        (3, (1u16 << 12).to_le_bytes().to_vec(), 0x0004), // CoE emergency from the master
    ] {
        let r = mailbox(&mut e, sii::MBX_OUT_START, 128, kind, &body, sii::MBX_IN_START, 128);
        let f = |i: usize| u16::from_le_bytes([r[i], r[i + 1]]);
        assert_eq!((f(0), r[5] & 0x0F, f(6), f(8)), (4, 0, 1, code), "mailbox type {kind}");
    }
}

/// A value longer than the mailbox (the 20-byte device name through a 34-byte SM1) is uploaded
/// in segments with the toggle bit; a wrong toggle aborts with 0x05030000.
#[test]
fn a_string_longer_than_the_mailbox_is_uploaded_in_segments() {
    let mut e = emu();
    to_preop(&mut e);
    sm(&mut e, 1, sii::MBX_IN_START, 34, 0x22);
    let up = |e: &mut Emulator<NoPhysics>, body: [u8; 8]| {
        mailbox(e, sii::MBX_OUT_START, 128, 3, &coe_sdo(body), sii::MBX_IN_START, 34)
    };
    let r = up(&mut e, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
    let n = u32::from_le_bytes(r[12..16].try_into().unwrap()) as usize;
    assert_eq!((r[8], n, u16::from_le_bytes([r[0], r[1]])), (0x41, sii::DEVICE_NAME.len(), 10));
    let (mut got, mut toggle) = (Vec::new(), 0u8);
    loop {
        let r = up(&mut e, [0x60 | (toggle << 4), 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(r[8] >> 5, 0, "upload segment response");
        assert_eq!((r[8] >> 4) & 1, toggle);
        let len = u16::from_le_bytes([r[0], r[1]]) as usize - 3;
        let unused = if len == 7 { ((r[8] >> 1) & 7) as usize } else { 0 };
        got.extend_from_slice(&r[9..9 + len - unused]);
        toggle ^= 1;
        if r[8] & 1 != 0 {
            break;
        }
    }
    assert_eq!(got, sii::DEVICE_NAME.as_bytes());
    up(&mut e, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
    let r = up(&mut e, [0x70, 0, 0, 0, 0, 0, 0, 0]);
    assert_eq!((r[8], u32::from_le_bytes(r[12..16].try_into().unwrap())), (0x80, 0x0503_0000), "wrong toggle");
}

/// A joint that counts its periods.
#[derive(Default)]
struct Counting(u64);
impl DrivePhysics for Counting {
    fn step(&mut self, _k: u64, _tau_m_nm: f64) {
        self.0 += 1;
    }
    fn motor_angle_rad(&self) -> f64 {
        0.0
    }
    fn motor_speed_rad_s(&self) -> f64 {
        0.0
    }
    fn joint_torque_nm(&self) -> f64 {
        0.0
    }
}

/// On a real network the joint moves by the time between cyclic frames (ESC clock), in whole
/// periods with the remainder carried, not one period per frame.
#[test]
fn the_joint_advances_by_the_real_time_between_cyclic_frames() {
    let id = sii::Identity { vendor_id: 0xB4D, product_code: 0x10402, revision: 1, serial: 7 };
    let mut e = Emulator::new(id, Scaling::new(1000, 1.0, 1.0), Counting::default());
    e.period_ns = 500_000;
    e.step_to(1_000_000_000);
    assert_eq!(e.physics.0, 0, "the first frame sets the start");
    let mut t = 1_000_000_000;
    for _ in 0..100 {
        t += 1_000_000; // a master at 1 kHz
        e.step_to(t);
    }
    assert_eq!(e.physics.0, 200, "100 ms of 0.5 ms periods");
    for _ in 0..100 {
        t += 300_000; // 0.3 ms frames: 0, 1, 0, 1, 1, …
        e.step_to(t);
    }
    assert_eq!(e.physics.0, 260, "30 ms more");
    t += 10_000_000_000; // a 10 s silence: at most MAX_CATCH_UP_PERIODS
    e.step_to(t);
    assert_eq!(e.physics.0, 260 + MAX_CATCH_UP_PERIODS);
    assert_eq!(e.stats.periods_skipped, 20_000 - MAX_CATCH_UP_PERIODS);
}

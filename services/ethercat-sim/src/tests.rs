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
    assert_eq!(kinds, [10, 30, 40, 41, 0xFFFF]);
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

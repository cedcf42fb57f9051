//! Building frames and bringing the emulator to OP through them, for tests and the allocation
//! proof (set-up code: it allocates).

use crate::{esc, sii, DrivePhysics, Emulator, ETHERTYPE};

/// The master's MAC in test frames.
pub const MASTER_MAC: [u8; 6] = [0x10, 0x10, 0x10, 0x10, 0x10, 0x10];

/// An Ethernet frame with one datagram.
pub fn frame(command: u8, adp: u16, ado: u16, data: &[u8]) -> Vec<u8> {
    let mut f = vec![0xFFu8; 6];
    f.extend_from_slice(&MASTER_MAC);
    f.extend_from_slice(&ETHERTYPE.to_be_bytes());
    f.extend_from_slice(&(((12 + data.len()) as u16) | 0x1000).to_le_bytes());
    f.extend_from_slice(&[command, 0x42]);
    f.extend_from_slice(&adp.to_le_bytes());
    f.extend_from_slice(&ado.to_le_bytes());
    f.extend_from_slice(&(data.len() as u16).to_le_bytes());
    f.extend_from_slice(&[0, 0]);
    f.extend_from_slice(data);
    f.extend_from_slice(&[0, 0]);
    f.resize(f.len().max(60), 0);
    f
}

fn send<P: DrivePhysics>(e: &mut Emulator<P>, command: u8, adp: u16, ado: u16, data: &[u8]) {
    let f = frame(command, adp, ado, data);
    let mut r = vec![0u8; f.len()];
    e.process(&f, &mut r);
}

/// Station 0x1000, mailboxes, CST through SDO, SM2/SM3 and FMMUs (outputs at logical 0, 5 B;
/// inputs at 5, 13 B), then SAFE-OP and OP: what the master's start-up does.
pub fn to_op<P: DrivePhysics>(e: &mut Emulator<P>) {
    use esc::{cmd, reg};
    send(e, cmd::APWR, 0, reg::STATION_ADDRESS, &0x1000u16.to_le_bytes());
    let sm = |e: &mut Emulator<P>, n: u16, start: u16, len: u16, control: u8| {
        let mut b = [0u8; 8];
        b[0..2].copy_from_slice(&start.to_le_bytes());
        b[2..4].copy_from_slice(&len.to_le_bytes());
        b[4] = control;
        b[6] = 1;
        send(e, cmd::FPWR, 0x1000, reg::SM0 + 8 * n, &b);
    };
    sm(e, 0, sii::MBX_OUT_START, sii::MBX_SIZE, 0x26);
    sm(e, 1, sii::MBX_IN_START, sii::MBX_SIZE, 0x22);
    send(e, cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::PREOP, 0]);
    let mut m = [0u8; sii::MBX_SIZE as usize];
    m[0..2].copy_from_slice(&10u16.to_le_bytes());
    m[5] = crate::coe::mbx::TYPE_COE | 0x10;
    m[6..8].copy_from_slice(&(2u16 << 12).to_le_bytes());
    m[8..16].copy_from_slice(&[0x2F, 0x60, 0x60, 0, 10, 0, 0, 0]);
    send(e, cmd::FPWR, 0x1000, sii::MBX_OUT_START, &m);
    send(e, cmd::FPRD, 0x1000, sii::MBX_IN_START, &[0; sii::MBX_SIZE as usize]);
    sm(e, 2, sii::OUTPUTS_START, 5, 0x64);
    sm(e, 3, sii::INPUTS_START, 13, 0x20);
    for (n, logical, len, phys, kind) in [(0u16, 0u32, 5u16, sii::OUTPUTS_START, 2u8), (1, 5, 13, sii::INPUTS_START, 1)]
    {
        let mut b = [0u8; 16];
        b[0..4].copy_from_slice(&logical.to_le_bytes());
        b[4..6].copy_from_slice(&len.to_le_bytes());
        b[7] = 7;
        b[8..10].copy_from_slice(&phys.to_le_bytes());
        b[11] = kind;
        b[12] = 1;
        send(e, cmd::FPWR, 0x1000, reg::FMMU0 + 16 * n, &b);
    }
    send(e, cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::SAFEOP, 0]);
    send(e, cmd::FPWR, 0x1000, reg::AL_CONTROL, &[esc::al::OP, 0]);
    assert_eq!(e.esc.al_state(), esc::al::OP, "AL status code {:#06x}", e.esc.al_code());
}

/// The cyclic LRW frame of [`to_op`]'s layout (18 bytes of process data).
pub fn lrw_frame() -> Vec<u8> {
    frame(esc::cmd::LRW, 0, 0, &[0u8; 18])
}

/// Offset of the process data in [`lrw_frame`].
pub const LRW_DATA: usize = 26;

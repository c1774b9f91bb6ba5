//! Unitree's `unitree_hg` and `unitree_api` messages as serde structs, field
//! by field in IDL order, so rustdds' CDR (XCDR1, little endian) encoding is
//! byte-for-byte what CycloneDDS sends for the same `@final` IDL.
//!
//! The checksum of `LowCmd_` / `LowState_` is not computed over those CDR
//! bytes but over the C struct's memory layout (natural alignment, padding
//! after the leading bytes and after each motor's `mode`): [`LowCmd::c_layout`]
//! and [`LowState::c_layout`] write that layout, [`crc32_words`] checksums it.

use serde::{Deserialize, Serialize};
use serde_big_array::BigArray;

/// Motor slots in `LowCmd_` / `LowState_` (29 joints used, 6 spare).
pub const MOTOR_SLOTS: usize = 35;
/// Motors of one Dex3-1 hand.
pub const HAND_MOTORS: usize = 7;

/// Wire type names (DDS type names use `::`).
pub mod type_names {
    /// hg `LowCmd_` (also on `rt/arm_sdk`).
    pub const LOW_CMD: &str = "unitree_hg::msg::dds_::LowCmd_";
    /// hg `LowState_`.
    pub const LOW_STATE: &str = "unitree_hg::msg::dds_::LowState_";
    /// hg `HandCmd_`.
    pub const HAND_CMD: &str = "unitree_hg::msg::dds_::HandCmd_";
    /// hg `HandState_`.
    pub const HAND_STATE: &str = "unitree_hg::msg::dds_::HandState_";
    /// `unitree_api` `Request_`.
    pub const REQUEST: &str = "unitree_api::msg::dds_::Request_";
    /// `unitree_api` `Response_`.
    pub const RESPONSE: &str = "unitree_api::msg::dds_::Response_";
}

/// `MotorCmd_`: `mode` 1 enables the motor, 0 disables it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MotorCmd {
    pub mode: u8,
    pub q: f32,
    pub dq: f32,
    pub tau: f32,
    pub kp: f32,
    pub kd: f32,
    pub reserve: u32,
}

/// `LowCmd_` (on `rt/lowcmd` and `rt/arm_sdk`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LowCmd {
    pub mode_pr: u8,
    pub mode_machine: u8,
    #[serde(with = "BigArray")]
    pub motor_cmd: [MotorCmd; MOTOR_SLOTS],
    pub reserve: [u32; 4],
    pub crc: u32,
}

impl Default for LowCmd {
    fn default() -> Self {
        LowCmd { mode_pr: 0, mode_machine: 0, motor_cmd: [MotorCmd::default(); MOTOR_SLOTS], reserve: [0; 4], crc: 0 }
    }
}

/// Bytes of `LowCmd_` in C memory (250 little-endian u32 words).
pub const LOW_CMD_C_BYTES: usize = 1004;
/// Bytes of `LowState_` in C memory (523 words).
pub const LOW_STATE_C_BYTES: usize = 2092;

/// Writes little-endian values at C alignment into a byte buffer.
struct CLayout(Vec<u8>);

impl CLayout {
    fn with_capacity(n: usize) -> Self {
        CLayout(Vec::with_capacity(n))
    }
    fn pad_to(&mut self, align: usize) {
        while !self.0.len().is_multiple_of(align) {
            self.0.push(0);
        }
    }
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: i16) {
        self.pad_to(2);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.pad_to(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.pad_to(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
}

impl LowCmd {
    /// The C struct's memory image (1004 bytes), the checksum's input.
    pub fn c_layout(&self) -> Vec<u8> {
        let mut w = CLayout::with_capacity(LOW_CMD_C_BYTES);
        w.u8(self.mode_pr);
        w.u8(self.mode_machine);
        for m in &self.motor_cmd {
            w.pad_to(4); // MotorCmd_ is 4-aligned
            w.u8(m.mode);
            for v in [m.q, m.dq, m.tau, m.kp, m.kd] {
                w.f32(v);
            }
            w.u32(m.reserve);
        }
        for r in self.reserve {
            w.u32(r);
        }
        w.u32(self.crc);
        w.0
    }

    /// The checksum of this command (over the C layout, `crc` excluded).
    pub fn compute_crc(&self) -> u32 {
        crc32_words(&self.c_layout())
    }

    /// Sets `crc` to [`LowCmd::compute_crc`].
    pub fn seal(&mut self) {
        self.crc = self.compute_crc();
    }
}

/// `MotorState_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct MotorState {
    pub mode: u8,
    pub q: f32,
    pub dq: f32,
    pub ddq: f32,
    pub tau_est: f32,
    pub temperature: [i16; 2],
    pub vol: f32,
    pub sensor: [u32; 2],
    pub motorstate: u32,
    pub reserve: [u32; 4],
}

/// `IMUState_`: quaternion (w, x, y, z), gyroscope rad/s, accelerometer m/s².
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ImuState {
    pub quaternion: [f32; 4],
    pub gyroscope: [f32; 3],
    pub accelerometer: [f32; 3],
    pub rpy: [f32; 3],
    pub temperature: i16,
}

/// `LowState_` (on `rt/lowstate`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LowState {
    pub version: [u32; 2],
    pub mode_pr: u8,
    pub mode_machine: u8,
    pub tick: u32,
    pub imu_state: ImuState,
    #[serde(with = "BigArray")]
    pub motor_state: [MotorState; MOTOR_SLOTS],
    #[serde(with = "BigArray")]
    pub wireless_remote: [u8; 40],
    pub reserve: [u32; 4],
    pub crc: u32,
}

impl Default for LowState {
    fn default() -> Self {
        LowState {
            version: [0; 2],
            mode_pr: 0,
            mode_machine: 0,
            tick: 0,
            imu_state: ImuState::default(),
            motor_state: [MotorState::default(); MOTOR_SLOTS],
            wireless_remote: [0; 40],
            reserve: [0; 4],
            crc: 0,
        }
    }
}

impl LowState {
    /// The C struct's memory image (2092 bytes).
    pub fn c_layout(&self) -> Vec<u8> {
        let mut w = CLayout::with_capacity(LOW_STATE_C_BYTES);
        w.u32(self.version[0]);
        w.u32(self.version[1]);
        w.u8(self.mode_pr);
        w.u8(self.mode_machine);
        w.u32(self.tick);
        let imu = &self.imu_state;
        for v in imu.quaternion.iter().chain(&imu.gyroscope).chain(&imu.accelerometer).chain(&imu.rpy) {
            w.f32(*v);
        }
        w.u16(imu.temperature);
        for m in &self.motor_state {
            w.pad_to(4);
            w.u8(m.mode);
            for v in [m.q, m.dq, m.ddq, m.tau_est] {
                w.f32(v);
            }
            w.u16(m.temperature[0]);
            w.u16(m.temperature[1]);
            w.f32(m.vol);
            for v in m.sensor.iter().chain(std::iter::once(&m.motorstate)).chain(&m.reserve) {
                w.u32(*v);
            }
        }
        for b in self.wireless_remote {
            w.u8(b);
        }
        for r in self.reserve {
            w.u32(r);
        }
        w.u32(self.crc);
        w.0
    }

    /// The checksum this state should carry.
    pub fn compute_crc(&self) -> u32 {
        crc32_words(&self.c_layout())
    }
}

/// `HandCmd_` (on `rt/dex3/{left,right}/cmd`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HandCmd {
    pub motor_cmd: Vec<MotorCmd>,
    pub reserve: [u32; 4],
}

/// `PressSensorState_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct PressSensorState {
    pub pressure: [f32; 12],
    pub temperature: [f32; 12],
    pub lost: u32,
    pub reserve: u32,
}

/// `HandState_` (on `rt/dex3/{left,right}/state`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HandState {
    pub motor_state: Vec<MotorState>,
    pub press_sensor_state: Vec<PressSensorState>,
    pub imu_state: ImuState,
    pub power_v: f32,
    pub power_a: f32,
    pub system_v: f32,
    pub device_v: f32,
    pub error: [u32; 2],
    pub reserve: [u32; 2],
}

/// `RequestIdentity_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestIdentity {
    pub id: i64,
    pub api_id: i64,
}

/// `RequestLease_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestLease {
    pub id: i64,
}

/// `RequestPolicy_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestPolicy {
    pub priority: i32,
    pub noreply: bool,
}

/// `RequestHeader_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestHeader {
    pub identity: RequestIdentity,
    pub lease: RequestLease,
    pub policy: RequestPolicy,
}

/// `Request_` (on `rt/api/<service>/request`): `parameter` is JSON.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Request {
    pub header: RequestHeader,
    pub parameter: String,
    pub binary: Vec<u8>,
}

/// `ResponseStatus_`: 0 ok.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResponseStatus {
    pub code: i32,
}

/// `ResponseHeader_`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ResponseHeader {
    pub identity: RequestIdentity,
    pub status: ResponseStatus,
}

/// `Response_` (on `rt/api/<service>/response`), matched by `identity.id`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Response {
    pub header: ResponseHeader,
    pub data: String,
    pub binary: Vec<u8>,
}

const CRC_POLY: u32 = 0x04C1_1DB7;

/// The byte-at-a-time table of CRC-32/MPEG-2.
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u32) << 24;
        let mut k = 0;
        while k < 8 {
            crc = if crc & 0x8000_0000 != 0 { (crc << 1) ^ CRC_POLY } else { crc << 1 };
            k += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
};

/// CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, no reflection, no final
/// xor) over a byte string, most significant bit first.
pub fn crc32_mpeg2(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0xFFFF_FFFFu32, |crc, &b| (crc << 8) ^ CRC_TABLE[((crc >> 24) as u8 ^ b) as usize])
}

/// Unitree's checksum of a C layout: the little-endian u32 words of
/// `layout`, all but the last (the `crc` field itself), each fed most
/// significant byte first into CRC-32/MPEG-2.
pub fn crc32_words(layout: &[u8]) -> u32 {
    let words = layout.len() / 4;
    let mut be = Vec::with_capacity(words.saturating_sub(1) * 4);
    for w in layout.chunks_exact(4).take(words.saturating_sub(1)) {
        be.extend_from_slice(&[w[3], w[2], w[1], w[0]]);
    }
    crc32_mpeg2(&be)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustdds::serialization::to_vec;

    type Le = byteorder::LittleEndian;

    #[test]
    fn crc_vectors_from_the_reference() {
        assert_eq!(crc32_mpeg2(b"123456789"), 0x0376_E6E7);
        // 250 zero words: the crc runs over the first 249.
        assert_eq!(crc32_words(&[0u8; LOW_CMD_C_BYTES]), 0xFE17_2F9F);
    }

    /// Checksums that Unitree's own Python SDK (`unitree_sdk2py.utils.crc.CRC`
    /// of `unitree-sdk2py-dimos` 1.0.3) computes for these two messages:
    /// every field of both C layouts is in the right place.
    #[test]
    fn crcs_match_unitrees_sdk() {
        let mut s = LowState { version: [1, 2], mode_pr: 1, mode_machine: 5, tick: 7, ..Default::default() };
        s.imu_state.quaternion = [1.0, 0.0, 0.0, 0.0];
        s.imu_state.accelerometer = [0.0, 0.0, 9.81];
        s.imu_state.temperature = 33;
        for (i, m) in s.motor_state.iter_mut().enumerate() {
            m.mode = 1;
            m.q = (0.01 * i as f64) as f32;
            m.temperature = [30 + i as i16, 31];
            m.motorstate = i as u32;
        }
        s.wireless_remote = std::array::from_fn(|i| i as u8);
        assert_eq!(s.compute_crc(), 0x5313_9E28);
        let mut c = LowCmd { mode_pr: 0, mode_machine: 5, reserve: [0, 0, 0, 9], ..Default::default() };
        for (i, m) in c.motor_cmd.iter_mut().enumerate().take(29) {
            *m = MotorCmd { mode: 1, q: (0.01 * i as f64) as f32, kp: 40.0, kd: 1.0, ..Default::default() };
        }
        c.motor_cmd[29].q = 0.5;
        assert_eq!(c.compute_crc(), 0x6269_2977);
    }

    #[test]
    fn c_layouts_have_the_c_sizes() {
        assert_eq!(LowCmd::default().c_layout().len(), LOW_CMD_C_BYTES);
        assert_eq!(LowState::default().c_layout().len(), LOW_STATE_C_BYTES);
        assert_eq!(LowCmd::default().compute_crc(), 0xFE17_2F9F);
    }

    #[test]
    fn c_layout_pads_after_mode() {
        let mut c = LowCmd { mode_pr: 1, mode_machine: 5, ..Default::default() };
        c.motor_cmd[0] = MotorCmd { mode: 1, q: 0.5, dq: 0.0, tau: 0.0, kp: 60.0, kd: 1.0, reserve: 0 };
        c.motor_cmd[34].reserve = 0xAABB_CCDD;
        c.crc = 0x1234_5678;
        let b = c.c_layout();
        assert_eq!(&b[0..4], &[1, 5, 0, 0]);
        assert_eq!(&b[4..8], &[1, 0, 0, 0], "mode, then 3 bytes of padding");
        assert_eq!(&b[8..12], &0.5f32.to_le_bytes());
        assert_eq!(&b[20..24], &60.0f32.to_le_bytes());
        assert_eq!(&b[980..984], &0xAABB_CCDDu32.to_le_bytes(), "motor 34's reserve ends the motors");
        assert_eq!(&b[1000..1004], &0x1234_5678u32.to_le_bytes());
        // The crc field itself is not part of the checksum.
        let before = c.compute_crc();
        c.crc = 0;
        assert_eq!(c.compute_crc(), before);
        // Every other field is.
        c.motor_cmd[12].kd = 2.0;
        assert_ne!(c.compute_crc(), before);
    }

    #[test]
    fn cdr_bodies_have_the_wire_sizes() -> Result<(), rustdds::serialization::Error> {
        // CDR packs each motor's `mode` right after the previous field, so the
        // body is 1000 bytes where the C struct is 1004.
        assert_eq!(to_vec::<_, Le>(&LowCmd::default())?.len(), 1000);
        let mut c = LowCmd { mode_pr: 1, mode_machine: 7, ..Default::default() };
        c.motor_cmd[0].mode = 1;
        c.motor_cmd[0].q = 1.5;
        let b = to_vec::<_, Le>(&c)?;
        assert_eq!(&b[0..3], &[1, 7, 1]);
        assert_eq!(&b[4..8], &1.5f32.to_le_bytes());
        let back: LowCmd = rustdds::serialization::from_bytes::<LowCmd, Le>(&b)?.0;
        assert_eq!(back, c);
        let s = LowState { tick: 9, ..Default::default() };
        let b = to_vec::<_, Le>(&s)?;
        let back: LowState = rustdds::serialization::from_bytes::<LowState, Le>(&b)?.0;
        assert_eq!(back, s);
        let r = Request {
            header: RequestHeader { identity: RequestIdentity { id: 3, api_id: 7105 }, ..Default::default() },
            parameter: "{}".to_owned(),
            binary: vec![],
        };
        let b = to_vec::<_, Le>(&r)?;
        // identity (16) + lease (8) + policy (4 + 1, padded) + string length.
        assert_eq!(&b[0..8], &3i64.to_le_bytes());
        assert_eq!(&b[8..16], &7105i64.to_le_bytes());
        Ok(())
    }
}

//! The gait table of paper §III-E: 12 clip-level gait ids grouped into 7
//! locomotion primitives, each with a command profile.
//!
//! | primitive | gait ids |
//! |---|---|
//! | forward walk | 0, 1 |
//! | backward walk | 2, 3 |
//! | carry-and-walk | 4, 5 |
//! | run | 6, 7 |
//! | side-walk | 8, 9 |
//! | turn-left | 10 |
//! | turn-right | 11 |
//!
//! For primitives with several clips the caller either takes the canonical
//! clip (the lowest id of the group) or samples within the group; sampling is
//! a pure function of `(seed, draw)` so an episode replays bit for bit.
//!
//! Simplification: the paper gives the grouping but no numbers for the
//! profiles; the speed and acceleration limits below are conservative values
//! for the G1 (its pretrained walking policy was trained on |v| ≤ 1 m/s) and
//! are the same for every clip of a group.

use crate::error::{LocoError, Result};
use serde::{Deserialize, Serialize};

/// Number of clip-level gait ids.
pub const GAIT_COUNT: usize = 12;

/// The seven locomotion primitives exposed to the planner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Primitive {
    /// Forward walk, gait ids 0 and 1.
    ForwardWalk,
    /// Backward walk, gait ids 2 and 3.
    BackwardWalk,
    /// Walking while holding an object, gait ids 4 and 5.
    CarryAndWalk,
    /// Run, gait ids 6 and 7.
    Run,
    /// Lateral stepping, gait ids 8 and 9.
    SideWalk,
    /// In-place turn to the left (positive yaw rate), gait id 10.
    TurnLeft,
    /// In-place turn to the right (negative yaw rate), gait id 11.
    TurnRight,
}

impl Primitive {
    /// All primitives, in table order.
    pub const ALL: [Primitive; 7] = [
        Primitive::ForwardWalk,
        Primitive::BackwardWalk,
        Primitive::CarryAndWalk,
        Primitive::Run,
        Primitive::SideWalk,
        Primitive::TurnLeft,
        Primitive::TurnRight,
    ];

    /// The gait ids (clips) of this primitive, canonical first.
    pub fn gait_ids(self) -> &'static [u8] {
        match self {
            Primitive::ForwardWalk => &[0, 1],
            Primitive::BackwardWalk => &[2, 3],
            Primitive::CarryAndWalk => &[4, 5],
            Primitive::Run => &[6, 7],
            Primitive::SideWalk => &[8, 9],
            Primitive::TurnLeft => &[10],
            Primitive::TurnRight => &[11],
        }
    }

    /// The canonical clip of this primitive.
    pub fn canonical(self) -> GaitId {
        GaitId(self.gait_ids()[0])
    }

    /// The command profile shared by the clips of this primitive.
    pub fn profile(self) -> CommandProfile {
        // (vx min, vx max), (vy min, vy max), (wz min, wz max), accel (x, y, yaw)
        let p = |vx: (f64, f64), vy: (f64, f64), wz: (f64, f64), acc: [f64; 3]| CommandProfile {
            vx: Bounds::new(vx.0, vx.1),
            vy: Bounds::new(vy.0, vy.1),
            wz: Bounds::new(wz.0, wz.1),
            accel: acc,
        };
        match self {
            Primitive::ForwardWalk => p((0.0, 0.6), (-0.1, 0.1), (-0.5, 0.5), [0.5, 0.3, 1.0]),
            Primitive::BackwardWalk => p((-0.3, 0.0), (-0.1, 0.1), (-0.3, 0.3), [0.4, 0.3, 0.8]),
            Primitive::CarryAndWalk => p((-0.2, 0.35), (-0.1, 0.1), (-0.4, 0.4), [0.25, 0.2, 0.6]),
            Primitive::Run => p((0.0, 1.2), (-0.1, 0.1), (-0.4, 0.4), [0.8, 0.3, 1.0]),
            Primitive::SideWalk => p((-0.1, 0.1), (-0.3, 0.3), (-0.3, 0.3), [0.3, 0.4, 0.8]),
            Primitive::TurnLeft => p((-0.05, 0.05), (-0.05, 0.05), (0.0, 0.8), [0.3, 0.3, 1.5]),
            Primitive::TurnRight => p((-0.05, 0.05), (-0.05, 0.05), (-0.8, 0.0), [0.3, 0.3, 1.5]),
        }
    }
}

/// A validated clip-level gait id in `0..12`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "u32", into = "u32")]
pub struct GaitId(u8);

impl GaitId {
    /// Validates a raw gait id; an unknown one is an
    /// [`LocoError::InvalidArgument`] naming `field`.
    pub fn parse(field: &str, raw: i64) -> Result<Self> {
        if (0..GAIT_COUNT as i64).contains(&raw) {
            Ok(GaitId(raw as u8))
        } else {
            Err(LocoError::invalid(field, format!("unknown gait id {raw}, expected 0..={}", GAIT_COUNT - 1)))
        }
    }

    /// The raw id.
    pub fn get(self) -> u8 {
        self.0
    }

    /// The primitive this clip belongs to.
    pub fn primitive(self) -> Primitive {
        match self.0 {
            0 | 1 => Primitive::ForwardWalk,
            2 | 3 => Primitive::BackwardWalk,
            4 | 5 => Primitive::CarryAndWalk,
            6 | 7 => Primitive::Run,
            8 | 9 => Primitive::SideWalk,
            10 => Primitive::TurnLeft,
            _ => Primitive::TurnRight,
        }
    }

    /// The command profile of this clip (that of its primitive).
    pub fn profile(self) -> CommandProfile {
        self.primitive().profile()
    }
}

impl TryFrom<u32> for GaitId {
    type Error = LocoError;
    fn try_from(raw: u32) -> Result<Self> {
        GaitId::parse("gait_id", i64::from(raw))
    }
}

impl From<GaitId> for u32 {
    fn from(g: GaitId) -> u32 {
        u32::from(g.0)
    }
}

/// How a clip is chosen within a primitive's group.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum ClipSelection {
    /// Always the canonical (lowest) id of the group.
    #[default]
    Canonical,
    /// Sampled uniformly within the group from a seeded, stateless generator.
    Sampled {
        /// Episode seed.
        seed: u64,
    },
}

impl ClipSelection {
    /// The clip for `primitive` at the `draw`-th selection of an episode
    /// (draws are numbered by the caller, e.g. per path segment).
    pub fn select(self, primitive: Primitive, draw: u64) -> GaitId {
        let ids = primitive.gait_ids();
        match self {
            ClipSelection::Canonical => GaitId(ids[0]),
            ClipSelection::Sampled { seed } => {
                let r = splitmix64(seed ^ draw.wrapping_mul(0xA076_1D64_78BD_642F));
                GaitId(ids[(r % ids.len() as u64) as usize])
            }
        }
    }
}

/// SplitMix64 finaliser: a stateless, well-mixed hash used for clip sampling.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A closed interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    /// Lower end.
    pub min: f64,
    /// Upper end.
    pub max: f64,
}

impl Bounds {
    /// `[min, max]`.
    pub const fn new(min: f64, max: f64) -> Self {
        Self { min, max }
    }

    /// `v` clamped into the interval.
    pub fn clamp(&self, v: f64) -> f64 {
        v.max(self.min).min(self.max)
    }
}

/// A base velocity command in the pelvis (heading) frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BaseVelocity {
    /// Forward speed, m/s.
    pub vx: f64,
    /// Leftward speed, m/s.
    pub vy: f64,
    /// Yaw rate, rad/s (counter-clockwise positive).
    pub wz: f64,
}

/// Speed and acceleration limits of one primitive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CommandProfile {
    /// Forward speed range, m/s.
    pub vx: Bounds,
    /// Lateral speed range, m/s.
    pub vy: Bounds,
    /// Yaw-rate range, rad/s.
    pub wz: Bounds,
    /// Acceleration limits `[ax (m/s²), ay (m/s²), yaw (rad/s²)]`.
    pub accel: [f64; 3],
}

impl CommandProfile {
    /// `cmd` clipped to the speed ranges.
    pub fn clamp(&self, cmd: BaseVelocity) -> BaseVelocity {
        BaseVelocity { vx: self.vx.clamp(cmd.vx), vy: self.vy.clamp(cmd.vy), wz: self.wz.clamp(cmd.wz) }
    }

    /// `cmd` clipped to the speed ranges and then rate-limited from `prev`
    /// over `dt` seconds. Acceleration limits always win over the speed
    /// ranges, so switching primitives ramps instead of jumping.
    pub fn shape(&self, prev: BaseVelocity, cmd: BaseVelocity, dt: f64) -> BaseVelocity {
        let c = self.clamp(cmd);
        let dt = dt.max(0.0);
        let step = |p: f64, t: f64, a: f64| p + (t - p).clamp(-a * dt, a * dt);
        BaseVelocity {
            vx: step(prev.vx, c.vx, self.accel[0]),
            vy: step(prev.vy, c.vy, self.accel[1]),
            wz: step(prev.wz, c.wz, self.accel[2]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_exactly_the_papers() {
        let expect: [(Primitive, &[u8]); 7] = [
            (Primitive::ForwardWalk, &[0, 1]),
            (Primitive::BackwardWalk, &[2, 3]),
            (Primitive::CarryAndWalk, &[4, 5]),
            (Primitive::Run, &[6, 7]),
            (Primitive::SideWalk, &[8, 9]),
            (Primitive::TurnLeft, &[10]),
            (Primitive::TurnRight, &[11]),
        ];
        let mut seen = Vec::new();
        for (p, ids) in expect {
            assert_eq!(p.gait_ids(), ids);
            for &id in ids {
                let g = GaitId::parse("g", i64::from(id)).unwrap();
                assert_eq!(g.primitive(), p);
                seen.push(id);
            }
        }
        seen.sort_unstable();
        assert_eq!(seen, (0..12).collect::<Vec<u8>>());
    }

    #[test]
    fn unknown_gait_id_names_the_field() {
        for raw in [-1, 12, 99] {
            let err = GaitId::parse("subtask.locomotion.gait_id", raw).unwrap_err();
            assert_eq!(err.field(), Some("subtask.locomotion.gait_id"));
            assert!(err.to_string().contains(&raw.to_string()));
        }
        assert!(GaitId::try_from(12u32).is_err());
    }

    #[test]
    fn canonical_and_sampled_selection_stay_in_group() {
        for p in Primitive::ALL {
            assert_eq!(ClipSelection::Canonical.select(p, 7), p.canonical());
            let mut hits = std::collections::BTreeSet::new();
            for draw in 0..64 {
                let g = ClipSelection::Sampled { seed: 42 }.select(p, draw);
                assert_eq!(g.primitive(), p);
                hits.insert(g);
                // deterministic
                assert_eq!(g, ClipSelection::Sampled { seed: 42 }.select(p, draw));
            }
            assert_eq!(hits.len(), p.gait_ids().len(), "sampling covers the group of {p:?}");
        }
    }

    #[test]
    fn profiles_respect_direction_and_acceleration() {
        let prev = BaseVelocity::default();
        let want = BaseVelocity { vx: 5.0, vy: 5.0, wz: 5.0 };
        for p in Primitive::ALL {
            let prof = p.profile();
            let c = prof.clamp(want);
            assert!(c.vx <= prof.vx.max && c.vy <= prof.vy.max && c.wz <= prof.wz.max);
            let s = prof.shape(prev, want, 0.1);
            assert!(s.vx.abs() <= prof.accel[0] * 0.1 + 1e-12);
            assert!(s.wz.abs() <= prof.accel[2] * 0.1 + 1e-12);
        }
        assert!(Primitive::TurnLeft.profile().clamp(want).wz > 0.0);
        let back = BaseVelocity { vx: -5.0, ..want };
        assert!(Primitive::TurnRight.profile().clamp(back).wz <= 0.0);
        assert!(Primitive::BackwardWalk.profile().clamp(want).vx <= 0.0);
        assert!(Primitive::BackwardWalk.profile().clamp(back).vx < 0.0);
    }

    #[test]
    fn gait_id_serde_round_trips_and_rejects() {
        let g: GaitId = serde_json::from_str("10").unwrap();
        assert_eq!(g.primitive(), Primitive::TurnLeft);
        assert_eq!(serde_json::to_string(&g).unwrap(), "10");
        assert!(serde_json::from_str::<GaitId>("12").is_err());
    }
}

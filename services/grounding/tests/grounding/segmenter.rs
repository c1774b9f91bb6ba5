//! The sim segmenter's noise model: seeded, calibrated effects.

use cybo_grounding::frame::{Label, U16Image};
use cybo_grounding::segment::{SegmentInput, SimNoise, SimSegmenter};

const SW: u32 = 96;
const SH: u32 = 72;

/// Two cups (ids 1, 2) and a mug (3); a box (4) covers half of cup 2.
fn ids() -> (U16Image, Vec<Label>) {
    let mut data = vec![0u16; (SW * SH) as usize];
    let mut fill = |id: u16, u0: u32, v0: u32, u1: u32, v1: u32| {
        for v in v0..v1 {
            for u in u0..u1 {
                data[(v * SW + u) as usize] = id;
            }
        }
    };
    fill(1, 5, 10, 25, 40);
    fill(2, 35, 10, 55, 40);
    fill(3, 65, 10, 85, 40);
    fill(4, 45, 5, 60, 45);
    let label = |id: u16, c: &str, p: &[&str]| Label {
        id,
        category: c.into(),
        phrases: p.iter().map(|s| (*s).into()).collect(),
    };
    (
        U16Image { width: SW, height: SH, data: data.into() },
        vec![
            label(1, "cup", &["red cup"]),
            label(2, "cup", &["red cup"]),
            label(3, "mug", &["mug"]),
            label(4, "box", &["box"]),
        ],
    )
}

fn run(seg: &SimSegmenter, stamp: i64) -> Vec<(u32, f64)> {
    let (img, labels) = ids();
    let phrases = vec!["red cup".to_owned()];
    let input = SegmentInput {
        size: (SW, SH),
        image: None,
        phrases: &phrases,
        score_threshold: 0.0,
        instance_ids: Some(&img),
        labels: &labels,
        stamp_nanos: stamp,
        depth: None,
    };
    let out = seg.segment_sync(&input).unwrap_or_default();
    out[0].candidates.iter().map(|c| (c.mask.bbox().map_or(0, |b| b.0), c.score)).collect()
}

#[test]
fn noise_is_seeded_by_stamp() {
    let seg = SimSegmenter::new(SimNoise::default(), 0.1);
    assert_eq!(run(&seg, 7), run(&seg, 7));
    let differ = (0..20).any(|s| run(&seg, s) != run(&seg, 7));
    assert!(differ);
}

#[test]
fn misses_rise_with_occlusion_and_lookalikes_score_lower_and_ghosts_are_rare() {
    let seg = SimSegmenter::new(SimNoise::default(), 0.1);
    let n = 400;
    let (mut seen_free, mut seen_occluded, mut lookalike, mut ghosts) = (0, 0, 0, 0);
    let (mut s_free, mut s_look) = (0.0, 0.0);
    for stamp in 0..n {
        for (u0, score) in run(&seg, stamp) {
            match u0 {
                0..=10 => {
                    seen_free += 1;
                    s_free += score;
                }
                28..=40 => seen_occluded += 1,
                58..=70 => {
                    lookalike += 1;
                    s_look += score;
                }
                _ => ghosts += 1,
            }
        }
    }
    let nf = f64::from(n as i32);
    // 600 px reads as ≈ 3 m away: p_miss ≈ 0.02 + 0.08·1.5
    assert!(f64::from(seen_free) / nf > 0.8, "free cup seen {seen_free}/{n}");
    assert!(seen_occluded < seen_free - 40, "occluded {seen_occluded} vs free {seen_free}");
    let rate = f64::from(lookalike) / nf;
    assert!((0.15..0.45).contains(&rate), "lookalike rate {rate}");
    assert!(s_look / f64::from(lookalike.max(1)) < s_free / f64::from(seen_free.max(1)) - 0.3);
    let ghost_rate = f64::from(ghosts) / nf;
    assert!(ghost_rate < 0.06, "ghost rate {ghost_rate}");
}

#[test]
fn noise_off_gives_exact_masks() {
    let seg = SimSegmenter::new(SimNoise::off(), 0.1);
    let r = run(&seg, 3);
    assert_eq!(r.len(), 2, "{r:?}"); // the two cups, not the mug
    assert!(r.iter().all(|(_, s)| (*s - 0.92).abs() < 1e-9));
}

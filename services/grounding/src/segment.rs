//! The segmenter port: an image and phrases become, per phrase, candidate
//! masks with scores. Backends: [`SimSegmenter`] (from a simulator's
//! instance-id image and label table, with a seeded noise model) and
//! [`RemoteSegmenter`] (any `SegmenterService` over gRPC, e.g. the SAM3
//! server in `clients/sam3-server`).

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use cybo_proto::v1 as pb;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::frame::{FieldError, Label, U16Image};
use crate::mask::{Mask, first_nonzero};

/// One candidate mask of a phrase.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// The mask (image size).
    pub mask: Mask,
    /// Segmentation score in [0, 1].
    pub score: f64,
}

/// The candidates of one phrase, best first.
#[derive(Debug, Clone, PartialEq)]
pub struct PhraseCandidates {
    /// The phrase as asked.
    pub phrase: String,
    /// Candidates, highest score first.
    pub candidates: Vec<Candidate>,
}

/// What a segmenter is asked.
#[derive(Debug, Clone, Copy)]
pub struct SegmentInput<'a> {
    /// Image size (pixels).
    pub size: (u32, u32),
    /// The colour image (what a real segmenter looks at).
    pub image: Option<&'a pb::Image>,
    /// The phrases, each non-empty.
    pub phrases: &'a [String],
    /// Candidates below this score are dropped (0: the backend's default).
    pub score_threshold: f64,
    /// Simulation only: the instance-id image.
    pub instance_ids: Option<&'a U16Image>,
    /// Simulation only: its labels.
    pub labels: &'a [Label],
    /// Observation time, ns (seeds the simulated noise).
    pub stamp_nanos: i64,
    /// In-process only: the aligned depth (the sim noise uses it for distance).
    pub depth: Option<&'a U16Image>,
}

/// Why segmentation failed.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    /// A bad request field.
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The backend cannot be reached or answered badly.
    #[error("segmenter unavailable: {0}")]
    Unavailable(String),
}

/// The segmenter port.
#[tonic::async_trait]
pub trait Segmenter: Send + Sync + fmt::Debug {
    /// Per phrase, in `input.phrases` order, the candidates best first.
    async fn segment(&self, input: &SegmentInput<'_>) -> Result<Vec<PhraseCandidates>, SegmentError>;
}

/// Backend selection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmenterBackend {
    /// The simulator's instance ids with the noise model (default).
    #[default]
    Sim,
    /// A `SegmenterService` over gRPC.
    Remote,
}

/// Segmenter settings (`[segmenter]` of the grounding settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegmenterSettings {
    /// `sim` or `remote`.
    pub backend: SegmenterBackend,
    /// Candidates below this score are dropped.
    pub score_threshold: f64,
    /// The remote backend.
    pub remote: RemoteSettings,
    /// The sim backend's noise model.
    pub sim: SimNoise,
}

impl Default for SegmenterSettings {
    fn default() -> Self {
        Self {
            backend: SegmenterBackend::Sim,
            score_threshold: 0.3,
            remote: RemoteSettings::default(),
            sim: SimNoise::default(),
        }
    }
}

/// Where the remote segmenter is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteSettings {
    /// gRPC endpoint, e.g. `http://127.0.0.1:50070`.
    pub endpoint: String,
    /// Per-call timeout, ms (SAM3 takes 0.1–0.4 s a frame on one GPU).
    pub timeout_ms: u64,
}

impl Default for RemoteSettings {
    fn default() -> Self {
        Self { endpoint: "http://127.0.0.1:50070".to_owned(), timeout_ms: 5_000 }
    }
}

/// The sim segmenter's calibrated noise model. Every draw is seeded by
/// (`seed`, stamp, phrase, instance), so a frame segments identically on
/// replay and differently from the next frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimNoise {
    /// Turns every effect off (exact masks, fixed scores).
    pub enabled: bool,
    /// Seed mixed into every draw.
    pub seed: u64,
    /// Miss probability of a fully visible instance at the reference distance.
    pub miss_base: f64,
    /// Added miss probability per unit occluded-boundary fraction.
    pub miss_occlusion_gain: f64,
    /// Added miss probability per metre beyond `miss_distance_ref_m`.
    pub miss_distance_gain_per_m: f64,
    /// Distance up to which only `miss_base` applies, m.
    pub miss_distance_ref_m: f64,
    /// Instances with fewer visible pixels are never detected.
    pub min_area_px: usize,
    /// Without depth, distance is guessed from the area: an instance of this
    /// many pixels is taken to be at `miss_distance_ref_m`.
    pub reference_area_px: f64,
    /// Score when the phrase is one of the instance's phrases.
    pub score_exact: f64,
    /// Score when only the category (head noun) matches.
    pub score_category: f64,
    /// Score of a false positive on a lookalike category.
    pub score_lookalike: f64,
    /// Chance that a lookalike instance shows up as a false positive.
    pub lookalike_rate: f64,
    /// Gaussian score noise, σ.
    pub score_sigma: f64,
    /// Score lost per unit occluded-boundary fraction.
    pub score_occlusion_penalty: f64,
    /// Masks are eroded or dilated by a uniform draw in `-jitter_px..=jitter_px`.
    pub jitter_px: u32,
    /// Then each boundary pixel flips with this probability.
    pub boundary_flip: f64,
    /// Chance per phrase per frame of a transient ghost mask.
    pub ghost_rate: f64,
    /// Ghost score range.
    pub ghost_score: [f64; 2],
    /// Ghost radius range, pixels.
    pub ghost_radius_px: [u32; 2],
    /// Lookalike groups: a phrase's head noun → categories confused with it.
    pub lookalikes: BTreeMap<String, Vec<String>>,
}

impl Default for SimNoise {
    fn default() -> Self {
        let groups: [(&str, &[&str]); 8] = [
            ("cup", &["mug", "glass", "can"]),
            ("mug", &["cup", "glass"]),
            ("glass", &["cup", "mug", "bottle"]),
            ("bottle", &["can", "glass"]),
            ("can", &["bottle", "cup"]),
            ("bowl", &["plate", "cup"]),
            ("tray", &["plate", "box", "basket"]),
            ("basket", &["box", "tray", "bin"]),
        ];
        Self {
            enabled: true,
            seed: 0,
            miss_base: 0.02,
            miss_occlusion_gain: 0.6,
            miss_distance_gain_per_m: 0.08,
            miss_distance_ref_m: 1.5,
            min_area_px: 40,
            reference_area_px: 2500.0,
            score_exact: 0.92,
            score_category: 0.72,
            score_lookalike: 0.42,
            lookalike_rate: 0.3,
            score_sigma: 0.04,
            score_occlusion_penalty: 0.3,
            jitter_px: 1,
            boundary_flip: 0.15,
            ghost_rate: 0.02,
            ghost_score: [0.3, 0.55],
            ghost_radius_px: [6, 24],
            lookalikes: groups
                .iter()
                .map(|(k, v)| ((*k).to_owned(), v.iter().map(|s| (*s).to_owned()).collect()))
                .collect(),
        }
    }
}

impl SimNoise {
    /// The model with every effect off.
    pub fn off() -> Self {
        Self { enabled: false, ..Self::default() }
    }
}

/// Lower case, single spaces, without a leading article.
pub fn normalise_phrase(s: &str) -> String {
    let words: Vec<String> = s.split_whitespace().map(str::to_lowercase).collect();
    let skip = usize::from(matches!(words.first().map(String::as_str), Some("the" | "a" | "an")) && words.len() > 1);
    words[skip..].join(" ")
}

fn head_noun(s: &str) -> &str {
    s.rsplit(' ').next().unwrap_or(s)
}

/// How well a phrase names a labelled instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum MatchLevel {
    /// A category the phrase's noun is confused with.
    Lookalike,
    /// Same category, other attributes (or none).
    Category,
    /// One of the instance's phrases.
    Exact,
}

/// The match level of `phrase` (normalised) for `label`.
pub fn match_level(phrase: &str, label: &Label, lookalikes: &BTreeMap<String, Vec<String>>) -> Option<MatchLevel> {
    let cat = normalise_phrase(&label.category);
    let phrases: Vec<String> = label.phrases.iter().map(|p| normalise_phrase(p)).collect();
    if phrase == cat || phrases.iter().any(|p| p == phrase) {
        return Some(MatchLevel::Exact);
    }
    let noun = head_noun(phrase);
    if noun == head_noun(&cat) || phrases.iter().any(|p| head_noun(p) == noun) {
        return Some(MatchLevel::Category);
    }
    lookalikes
        .get(noun)
        .is_some_and(|group| group.iter().any(|g| normalise_phrase(g) == cat))
        .then_some(MatchLevel::Lookalike)
}

/// Per-instance statistics of an instance-id image.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct InstanceStat {
    area: usize,
    bbox: (u32, u32, u32, u32),
    boundary: usize,
    occluded: usize,
}

impl InstanceStat {
    fn occlusion(&self) -> f64 {
        if self.boundary == 0 { 0.0 } else { self.occluded as f64 / self.boundary as f64 }
    }
}

/// The [`InstanceStat`] of every instance id of an image.
#[derive(Debug, Clone)]
struct InstanceStats {
    /// Per id, 1 + its index in `stats` (0: no pixel has it).
    slot: Vec<u16>,
    stats: Vec<InstanceStat>,
}

impl InstanceStats {
    fn get(&self, id: u16) -> Option<&InstanceStat> {
        self.index(id).map(|i| &self.stats[i])
    }

    fn index(&self, id: u16) -> Option<usize> {
        let slot = *self.slot.get(usize::from(id))?;
        (slot > 0).then(|| usize::from(slot - 1))
    }
}

/// Length of the run of `id` at the start of `row`.
fn run_len(row: &[u16], id: u16) -> usize {
    const CHUNK: usize = 16;
    let mut n = 0;
    for chunk in row.chunks(CHUNK) {
        if chunk.iter().fold(0u16, |a, &x| a | (x ^ id)) != 0 {
            return n + chunk.iter().position(|&x| x != id).unwrap_or(chunk.len());
        }
        n += chunk.len();
    }
    n
}

/// Area and bounding box (from the runs of each row), then boundary and
/// occluded-boundary pixels: a pixel is on the boundary when one of its 4
/// neighbours has another id or lies outside the image; that boundary is
/// occluded when the image border truncates it, or the neighbour is another
/// instance in front (nearer by more than 20 mm; without depth: an instance
/// whose box does not contain this one's).
fn instance_stats(ids: &U16Image, depth: Option<&U16Image>) -> InstanceStats {
    let (w, h) = (ids.width as usize, ids.height as usize);
    let data = &ids.data[..w * h];
    let max_id = data.iter().copied().max().unwrap_or(0);
    let mut out = InstanceStats { slot: vec![0u16; usize::from(max_id) + 1], stats: Vec::new() };
    if w == 0 || h == 0 {
        return out;
    }
    for (v, row) in data.chunks_exact(w).enumerate() {
        let v = v as u32;
        let mut u = 0;
        while u < w {
            let id = row[u];
            let n = run_len(&row[u..], id);
            if id != 0 {
                let (s, e) = (u as u32, (u + n) as u32);
                let slot = &mut out.slot[usize::from(id)];
                if *slot == 0 {
                    out.stats.push(InstanceStat { bbox: (s, v, e, v + 1), ..Default::default() });
                    *slot = out.stats.len() as u16; // at most 65535 non-zero ids
                }
                let st = &mut out.stats[usize::from(*slot - 1)];
                st.area += n;
                st.bbox = (st.bbox.0.min(s), st.bbox.1.min(v), st.bbox.2.max(e), st.bbox.3.max(v + 1));
            }
            u += n;
        }
    }
    let contains = |outer: (u32, u32, u32, u32), inner: (u32, u32, u32, u32)| {
        outer.0 <= inner.0 && outer.1 <= inner.1 && outer.2 >= inner.2 && outer.3 >= inner.3
    };
    let mut edge = vec![0u8; w];
    for v in 0..h {
        let row = &data[v * w..][..w];
        // candidates: instance pixels whose neighbour differs, or on the image border
        if v == 0 || v + 1 == h || w < 3 {
            for (e, &c) in edge.iter_mut().zip(row) {
                *e = u8::from(c != 0);
            }
        } else {
            let (up, down) = (&data[(v - 1) * w + 1..][..w - 2], &data[(v + 1) * w + 1..][..w - 2]);
            edge[0] = u8::from(row[0] != 0);
            edge[w - 1] = u8::from(row[w - 1] != 0);
            let (left, mid, right) = (&row[..w - 2], &row[1..w - 1], &row[2..]);
            let sides = left.iter().zip(right).zip(up.iter().zip(down));
            for ((e, &c), ((&l, &r), (&a, &b))) in edge[1..w - 1].iter_mut().zip(mid).zip(sides) {
                *e = u8::from(c != 0) & (u8::from(c != l) | u8::from(c != r) | u8::from(c != a) | u8::from(c != b));
            }
        }
        let mut next = 0;
        while let Some(i) = first_nonzero(&edge[next..]) {
            let u = next + i;
            next = u + 1;
            let id = row[u];
            let (u32u, v32) = (u as u32, v as u32);
            let mut boundary = false;
            let mut occluded = false;
            for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nu, nv) = (u as i64 + du, v as i64 + dv);
                if nu < 0 || nv < 0 || nu >= w as i64 || nv >= h as i64 {
                    boundary = true;
                    occluded = true; // truncated by the image border
                    continue;
                }
                let nid = data[nv as usize * w + nu as usize];
                if nid == id {
                    continue;
                }
                boundary = true;
                if nid == 0 {
                    continue;
                }
                let in_front = match depth {
                    Some(d) => {
                        let (a, b) = (d.get(u32u, v32), d.get(nu as u32, nv as u32));
                        a != 0 && b != 0 && u32::from(b) + 20 < u32::from(a)
                    }
                    None => match (out.get(nid), out.get(id)) {
                        (Some(nb), Some(ib)) => !contains(nb.bbox, ib.bbox),
                        _ => false,
                    },
                };
                occluded |= in_front;
            }
            if let Some(i) = out.index(id) {
                let s = &mut out.stats[i];
                s.boundary += usize::from(boundary);
                s.occluded += usize::from(occluded);
            }
        }
    }
    out
}

fn median_depth_of(ids: &U16Image, depth: &U16Image, id: u16, bbox: (u32, u32, u32, u32)) -> Option<f64> {
    let mut zs: Vec<u16> = Vec::new();
    let step = (((bbox.2 - bbox.0) * (bbox.3 - bbox.1)) as f64 / 400.0).sqrt().max(1.0) as usize;
    for v in (bbox.1..bbox.3).step_by(step) {
        for u in (bbox.0..bbox.2).step_by(step) {
            if ids.get(u, v) == id {
                let d = depth.get(u, v);
                if d != 0 {
                    zs.push(d);
                }
            }
        }
    }
    if zs.is_empty() {
        return None;
    }
    let mid = zs.len() / 2;
    let (_, m, _) = zs.select_nth_unstable(mid);
    Some(f64::from(*m) * 0.001)
}

fn mix(mut h: u64, x: u64) -> u64 {
    // splitmix64 step over the running hash
    h ^= x.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(h << 6).wrapping_add(h >> 2);
    h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    h ^ (h >> 31)
}

fn phrase_hash(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3))
}

/// The simulator-backed segmenter.
#[derive(Debug, Clone, Default)]
pub struct SimSegmenter {
    /// The noise model.
    pub noise: SimNoise,
    /// Default score threshold.
    pub score_threshold: f64,
}

impl SimSegmenter {
    /// A sim segmenter with this noise model and default threshold.
    pub fn new(noise: SimNoise, score_threshold: f64) -> Self {
        Self { noise, score_threshold }
    }

    /// The synchronous core of [`Segmenter::segment`].
    pub fn segment_sync(&self, input: &SegmentInput<'_>) -> Result<Vec<PhraseCandidates>, SegmentError> {
        let ids = input.instance_ids.ok_or_else(|| {
            FieldError::new("instance_ids", "the sim segmenter needs the simulator's instance-id image")
        })?;
        let n = &self.noise;
        let threshold = if input.score_threshold > 0.0 { input.score_threshold } else { self.score_threshold };
        let stats = instance_stats(ids, input.depth);
        let (w, h) = (ids.width, ids.height);
        let mut out = Vec::with_capacity(input.phrases.len());
        for phrase in input.phrases {
            let norm = normalise_phrase(phrase);
            let ph = phrase_hash(&norm);
            let base = mix(mix(n.seed, input.stamp_nanos as u64), ph);
            let mut cands: Vec<Candidate> = Vec::new();
            for label in input.labels {
                let Some(level) = match_level(&norm, label, &n.lookalikes) else { continue };
                let Some(stat) = stats.get(label.id) else { continue };
                let mut rng = ChaCha8Rng::seed_from_u64(mix(base, u64::from(label.id)));
                let occ = stat.occlusion();
                if !n.enabled && level == MatchLevel::Lookalike {
                    continue;
                }
                if n.enabled {
                    if stat.area < n.min_area_px {
                        tracing::trace!(phrase = %norm, id = label.id, area = stat.area, "too small");
                        continue;
                    }
                    let z = match input.depth.and_then(|d| median_depth_of(ids, d, label.id, stat.bbox)) {
                        Some(z) => z,
                        None => n.miss_distance_ref_m * (n.reference_area_px / stat.area as f64).sqrt(),
                    };
                    let p_miss = (n.miss_base
                        + n.miss_occlusion_gain * occ
                        + n.miss_distance_gain_per_m * (z - n.miss_distance_ref_m).max(0.0))
                    .clamp(0.0, 1.0);
                    if rng.random::<f64>() < p_miss {
                        tracing::trace!(phrase = %norm, id = label.id, area = stat.area, occ, z, p_miss, "missed");
                        continue;
                    }
                    if level == MatchLevel::Lookalike && rng.random::<f64>() >= n.lookalike_rate {
                        continue;
                    }
                }
                let mut mask = Mask::from_rows(w, h, stat.bbox, |u0, v, row| {
                    let at = (v as usize) * (w as usize) + u0 as usize;
                    let src = &ids.data[at..][..row.len()];
                    for (o, &id) in row.iter_mut().zip(src) {
                        *o = u8::from(id == label.id);
                    }
                });
                let base_score = match level {
                    MatchLevel::Exact => n.score_exact,
                    MatchLevel::Category => n.score_category,
                    MatchLevel::Lookalike => n.score_lookalike,
                };
                let mut score = base_score;
                if n.enabled {
                    let j = i64::from(n.jitter_px);
                    let r = if j > 0 { rng.random_range(-j..=j) } else { 0 };
                    mask = match r {
                        r if r > 0 => mask.dilated(r as u32),
                        r if r < 0 => mask.eroded((-r) as u32),
                        _ => mask,
                    };
                    if n.boundary_flip > 0.0 {
                        let p = n.boundary_flip;
                        mask = mask.jittered_boundary(|| rng.random::<f64>() < p);
                    }
                    let noise = Normal::new(0.0, n.score_sigma.max(0.0)).map_or(0.0, |d| d.sample(&mut rng));
                    score = base_score - n.score_occlusion_penalty * occ + noise;
                }
                let score = score.clamp(0.0, 1.0);
                if mask.area() > 0 && score >= threshold {
                    cands.push(Candidate { mask, score });
                }
            }
            if n.enabled && n.ghost_rate > 0.0 {
                let mut rng = ChaCha8Rng::seed_from_u64(mix(base, 0xD1B5_4A32_D192_ED03));
                if rng.random::<f64>() < n.ghost_rate {
                    let (r0, r1) = (
                        n.ghost_radius_px[0].min(n.ghost_radius_px[1]),
                        n.ghost_radius_px[0].max(n.ghost_radius_px[1]),
                    );
                    let r = f64::from(rng.random_range(r0.max(1)..=r1.max(1)));
                    let (cu, cv) = (rng.random_range(0.0..f64::from(w)), rng.random_range(0.0..f64::from(h)));
                    let (g0, g1) = (n.ghost_score[0].min(n.ghost_score[1]), n.ghost_score[0].max(n.ghost_score[1]));
                    let score = if g1 > g0 { rng.random_range(g0..g1) } else { g0 };
                    let aspect = rng.random_range(0.5..1.5);
                    let bbox = (
                        (cu - r * 1.5).max(0.0) as u32,
                        (cv - r * 1.5).max(0.0) as u32,
                        (cu + r * 1.5 + 1.0) as u32,
                        (cv + r * 1.5 + 1.0) as u32,
                    );
                    let mask = Mask::from_fn(w, h, bbox, |u, v| {
                        let (du, dv) = ((f64::from(u) - cu) / (r * aspect), (f64::from(v) - cv) / r);
                        du * du + dv * dv <= 1.0
                    });
                    if mask.area() > 0 && score >= threshold {
                        cands.push(Candidate { mask, score });
                    }
                }
            }
            cands.sort_by(|a, b| b.score.total_cmp(&a.score));
            out.push(PhraseCandidates { phrase: phrase.clone(), candidates: cands });
        }
        Ok(out)
    }
}

#[tonic::async_trait]
impl Segmenter for SimSegmenter {
    async fn segment(&self, input: &SegmentInput<'_>) -> Result<Vec<PhraseCandidates>, SegmentError> {
        self.segment_sync(input)
    }
}

/// A `SegmenterService` reached over gRPC.
#[derive(Debug, Clone)]
pub struct RemoteSegmenter {
    client: pb::segmenter_service_client::SegmenterServiceClient<cybo_runtime::TracedChannel>,
    timeout: Duration,
}

impl RemoteSegmenter {
    /// A client of `settings.endpoint`; connects on first use.
    pub fn connect_lazy(settings: &RemoteSettings) -> Result<Self, SegmentError> {
        let endpoint = tonic::transport::Endpoint::from_shared(settings.endpoint.clone())
            .map_err(|e| SegmentError::Unavailable(format!("bad endpoint {:?}: {e}", settings.endpoint)))?
            .connect_timeout(Duration::from_millis(settings.timeout_ms.max(1)));
        Ok(Self {
            client: pb::segmenter_service_client::SegmenterServiceClient::new(cybo_runtime::TracedChannel::new(
                endpoint.connect_lazy(),
            ))
            .max_decoding_message_size(256 << 20),
            timeout: Duration::from_millis(settings.timeout_ms.max(1)),
        })
    }
}

#[tonic::async_trait]
impl Segmenter for RemoteSegmenter {
    async fn segment(&self, input: &SegmentInput<'_>) -> Result<Vec<PhraseCandidates>, SegmentError> {
        let image = input
            .image
            .cloned()
            .ok_or_else(|| FieldError::new("observation.frame.rgb", "a remote segmenter needs the colour image"))?;
        let req = pb::SegmentRequest {
            image: Some(image),
            phrases: input.phrases.to_vec(),
            score_threshold: input.score_threshold,
            instance_ids: input.instance_ids.map(|i| i.to_proto(pb::ImageEncoding::InstanceU16)),
            labels: input
                .labels
                .iter()
                .map(|l| pb::InstanceLabel {
                    id: u32::from(l.id),
                    category: l.category.clone(),
                    phrases: l.phrases.clone(),
                })
                .collect(),
            stamp: Some(pb::Stamp { nanos: input.stamp_nanos }),
        };
        let mut request = tonic::Request::new(req);
        request.set_timeout(self.timeout);
        let resp = self
            .client
            .clone()
            .segment(request)
            .await
            .map_err(|s| SegmentError::Unavailable(format!("{:?}: {}", s.code(), s.message())))?
            .into_inner();
        from_response(resp, input.phrases, input.size)
    }
}

/// Decodes a `SegmentResponse` for `phrases` at image `size`.
pub fn from_response(
    resp: pb::SegmentResponse,
    phrases: &[String],
    size: (u32, u32),
) -> Result<Vec<PhraseCandidates>, SegmentError> {
    if resp.results.len() != phrases.len() {
        return Err(SegmentError::Unavailable(format!(
            "answered {} phrase results for {} phrases",
            resp.results.len(),
            phrases.len()
        )));
    }
    let mut out = Vec::with_capacity(phrases.len());
    for (i, (r, phrase)) in resp.results.into_iter().zip(phrases).enumerate() {
        let mut candidates = Vec::with_capacity(r.candidates.len());
        for (k, c) in r.candidates.into_iter().enumerate() {
            let rle = c
                .mask
                .ok_or_else(|| SegmentError::Unavailable(format!("results[{i}].candidates[{k}].mask missing")))?;
            let mask = Mask::from_rle(&rle, Some(size))
                .map_err(|e| SegmentError::Unavailable(format!("results[{i}].candidates[{k}].mask: {e}")))?;
            if !c.score.is_finite() {
                return Err(SegmentError::Unavailable(format!("results[{i}].candidates[{k}].score is not finite")));
            }
            candidates.push(Candidate { mask, score: c.score.clamp(0.0, 1.0) });
        }
        candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
        out.push(PhraseCandidates { phrase: phrase.clone(), candidates });
    }
    Ok(out)
}

/// Encodes candidates as a `SegmentResponse`.
pub fn to_response(results: Vec<PhraseCandidates>) -> pb::SegmentResponse {
    pb::SegmentResponse {
        results: results
            .into_iter()
            .map(|r| pb::PhraseSegments {
                phrase: r.phrase,
                candidates: r
                    .candidates
                    .into_iter()
                    .map(|c| pb::Candidate {
                        r#box: Some(c.mask.box_xyxy()),
                        mask: Some(c.mask.to_rle()),
                        score: c.score,
                    })
                    .collect(),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The segmenter before the Vec-indexed statistics and the row-based
    /// masks, kept to check that those give identical candidates.
    mod old {
        use std::collections::BTreeMap;

        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        use rand_distr::{Distribution, Normal};

        use super::super::*;
        use crate::mask::tests::reference;

        pub(super) fn instance_stats(ids: &U16Image, depth: Option<&U16Image>) -> BTreeMap<u16, InstanceStat> {
            let (w, h) = (ids.width, ids.height);
            let mut stats: BTreeMap<u16, InstanceStat> = BTreeMap::new();
            for v in 0..h {
                for u in 0..w {
                    let id = ids.get(u, v);
                    if id == 0 {
                        continue;
                    }
                    let s =
                        stats.entry(id).or_insert(InstanceStat { bbox: (u, v, u + 1, v + 1), ..Default::default() });
                    s.area += 1;
                    s.bbox = (s.bbox.0.min(u), s.bbox.1.min(v), s.bbox.2.max(u + 1), s.bbox.3.max(v + 1));
                }
            }
            let contains = |outer: (u32, u32, u32, u32), inner: (u32, u32, u32, u32)| {
                outer.0 <= inner.0 && outer.1 <= inner.1 && outer.2 >= inner.2 && outer.3 >= inner.3
            };
            let bboxes: BTreeMap<u16, (u32, u32, u32, u32)> = stats.iter().map(|(k, s)| (*k, s.bbox)).collect();
            for v in 0..h {
                for u in 0..w {
                    let id = ids.get(u, v);
                    if id == 0 {
                        continue;
                    }
                    let mut boundary = false;
                    let mut occluded = false;
                    for (du, dv) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                        let (nu, nv) = (i64::from(u) + du, i64::from(v) + dv);
                        if nu < 0 || nv < 0 || nu >= i64::from(w) || nv >= i64::from(h) {
                            boundary = true;
                            occluded = true; // truncated by the image border
                            continue;
                        }
                        let nid = ids.get(nu as u32, nv as u32);
                        if nid == id {
                            continue;
                        }
                        boundary = true;
                        if nid == 0 {
                            continue;
                        }
                        let in_front = match depth {
                            Some(d) => {
                                let (a, b) = (d.get(u, v), d.get(nu as u32, nv as u32));
                                a != 0 && b != 0 && u32::from(b) + 20 < u32::from(a)
                            }
                            None => match (bboxes.get(&nid), bboxes.get(&id)) {
                                (Some(&nb), Some(&ib)) => !contains(nb, ib),
                                _ => false,
                            },
                        };
                        occluded |= in_front;
                    }
                    if let Some(s) = stats.get_mut(&id) {
                        s.boundary += usize::from(boundary);
                        s.occluded += usize::from(occluded);
                    }
                }
            }
            stats
        }

        pub(super) fn segment_sync(
            seg: &SimSegmenter,
            input: &SegmentInput<'_>,
        ) -> Result<Vec<PhraseCandidates>, SegmentError> {
            let ids = input.instance_ids.ok_or_else(|| {
                FieldError::new("instance_ids", "the sim segmenter needs the simulator's instance-id image")
            })?;
            let n = &seg.noise;
            let threshold = if input.score_threshold > 0.0 { input.score_threshold } else { seg.score_threshold };
            let stats = instance_stats(ids, input.depth);
            let (w, h) = (ids.width, ids.height);
            let mut out = Vec::with_capacity(input.phrases.len());
            for phrase in input.phrases {
                let norm = normalise_phrase(phrase);
                let ph = phrase_hash(&norm);
                let base = mix(mix(n.seed, input.stamp_nanos as u64), ph);
                let mut cands: Vec<Candidate> = Vec::new();
                for label in input.labels {
                    let Some(level) = match_level(&norm, label, &n.lookalikes) else { continue };
                    let Some(stat) = stats.get(&label.id) else { continue };
                    let mut rng = ChaCha8Rng::seed_from_u64(mix(base, u64::from(label.id)));
                    let occ = stat.occlusion();
                    if !n.enabled && level == MatchLevel::Lookalike {
                        continue;
                    }
                    if n.enabled {
                        if stat.area < n.min_area_px {
                            tracing::trace!(phrase = %norm, id = label.id, area = stat.area, "too small");
                            continue;
                        }
                        let z = match input.depth.and_then(|d| median_depth_of(ids, d, label.id, stat.bbox)) {
                            Some(z) => z,
                            None => n.miss_distance_ref_m * (n.reference_area_px / stat.area as f64).sqrt(),
                        };
                        let p_miss = (n.miss_base
                            + n.miss_occlusion_gain * occ
                            + n.miss_distance_gain_per_m * (z - n.miss_distance_ref_m).max(0.0))
                        .clamp(0.0, 1.0);
                        if rng.random::<f64>() < p_miss {
                            tracing::trace!(phrase = %norm, id = label.id, area = stat.area, occ, z, p_miss, "missed");
                            continue;
                        }
                        if level == MatchLevel::Lookalike && rng.random::<f64>() >= n.lookalike_rate {
                            continue;
                        }
                    }
                    let mut mask = reference::from_fn(w, h, stat.bbox, |u, v| ids.get(u, v) == label.id);
                    let base_score = match level {
                        MatchLevel::Exact => n.score_exact,
                        MatchLevel::Category => n.score_category,
                        MatchLevel::Lookalike => n.score_lookalike,
                    };
                    let mut score = base_score;
                    if n.enabled {
                        let j = i64::from(n.jitter_px);
                        let r = if j > 0 { rng.random_range(-j..=j) } else { 0 };
                        mask = match r {
                            r if r > 0 => reference::dilated(&mask, r as u32),
                            r if r < 0 => reference::eroded(&mask, (-r) as u32),
                            _ => mask,
                        };
                        if n.boundary_flip > 0.0 {
                            let p = n.boundary_flip;
                            mask = reference::jittered_boundary(&mask, || rng.random::<f64>() < p);
                        }
                        let noise = Normal::new(0.0, n.score_sigma.max(0.0)).map_or(0.0, |d| d.sample(&mut rng));
                        score = base_score - n.score_occlusion_penalty * occ + noise;
                    }
                    let score = score.clamp(0.0, 1.0);
                    if mask.area() > 0 && score >= threshold {
                        cands.push(Candidate { mask, score });
                    }
                }
                if n.enabled && n.ghost_rate > 0.0 {
                    let mut rng = ChaCha8Rng::seed_from_u64(mix(base, 0xD1B5_4A32_D192_ED03));
                    if rng.random::<f64>() < n.ghost_rate {
                        let (r0, r1) = (
                            n.ghost_radius_px[0].min(n.ghost_radius_px[1]),
                            n.ghost_radius_px[0].max(n.ghost_radius_px[1]),
                        );
                        let r = f64::from(rng.random_range(r0.max(1)..=r1.max(1)));
                        let (cu, cv) = (rng.random_range(0.0..f64::from(w)), rng.random_range(0.0..f64::from(h)));
                        let (g0, g1) = (n.ghost_score[0].min(n.ghost_score[1]), n.ghost_score[0].max(n.ghost_score[1]));
                        let score = if g1 > g0 { rng.random_range(g0..g1) } else { g0 };
                        let aspect = rng.random_range(0.5..1.5);
                        let bbox = (
                            (cu - r * 1.5).max(0.0) as u32,
                            (cv - r * 1.5).max(0.0) as u32,
                            (cu + r * 1.5 + 1.0) as u32,
                            (cv + r * 1.5 + 1.0) as u32,
                        );
                        let mask = reference::from_fn(w, h, bbox, |u, v| {
                            let (du, dv) = ((f64::from(u) - cu) / (r * aspect), (f64::from(v) - cv) / r);
                            du * du + dv * dv <= 1.0
                        });
                        if mask.area() > 0 && score >= threshold {
                            cands.push(Candidate { mask, score });
                        }
                    }
                }
                cands.sort_by(|a, b| b.score.total_cmp(&a.score));
                out.push(PhraseCandidates { phrase: phrase.clone(), candidates: cands });
            }
            Ok(out)
        }
    }

    /// A random instance-id image (rectangles and discs painted far to
    /// near, some noise pixels, holes of id 0), its depth (with dropouts)
    /// and labels (some of ids not in the image, some ids without labels).
    fn random_scene(rng: &mut ChaCha8Rng, w: u32, h: u32) -> (U16Image, U16Image, Vec<Label>) {
        const CATS: [&str; 10] = ["cup", "mug", "glass", "bottle", "can", "bowl", "tray", "basket", "box", "table"];
        const COLOURS: [&str; 4] = ["red", "blue", "green", "big"];
        let n = rng.random_range(1..12u16);
        let big_ids = rng.random_bool(0.2);
        let id_of = |k: u16| if big_ids { k * 4099 % 65535 + 1 } else { k };
        let mut ids = vec![0u16; (w * h) as usize];
        let mut depth = vec![0u16; (w * h) as usize];
        // far to near: a later shape is nearer
        let mut z = rng.random_range(2000..4000u16);
        for k in 1..=n {
            let id = id_of(k);
            let (cu, cv) = (rng.random_range(-5.0..f64::from(w) + 5.0), rng.random_range(-5.0..f64::from(h) + 5.0));
            let r = rng.random_range(0.5..f64::from(w.max(h)) * if k == 1 { 1.0 } else { 0.4 } + 1.0);
            let disc = rng.random_bool(0.5);
            for v in 0..h {
                for u in 0..w {
                    let (du, dv) = (f64::from(u) - cu, f64::from(v) - cv);
                    let inside = if disc { du * du + dv * dv <= r * r } else { du.abs() <= r && dv.abs() <= 0.6 * r };
                    if inside {
                        let i = (v * w + u) as usize;
                        ids[i] = id;
                        depth[i] = z + rng.random_range(0..30);
                    }
                }
            }
            z = z.saturating_sub(rng.random_range(0..400));
        }
        for _ in 0..rng.random_range(0..(w * h / 20).max(1)) {
            let i = rng.random_range(0..(w * h) as usize);
            if rng.random_bool(0.5) {
                ids[i] = if rng.random_bool(0.3) { 0 } else { id_of(rng.random_range(1..=n)) };
            } else {
                depth[i] = 0;
            }
        }
        let keep: Vec<u16> = (1..=n + 2).filter(|_| rng.random_bool(0.9)).collect();
        let labels = keep
            .into_iter()
            .map(|k| {
                let cat = CATS[rng.random_range(0..CATS.len())];
                let colour = COLOURS[rng.random_range(0..COLOURS.len())];
                let phrases =
                    if rng.random_bool(0.5) { vec![format!("{colour} {cat}"), cat.to_owned()] } else { vec![] };
                Label { id: id_of(k), category: cat.to_owned(), phrases }
            })
            .collect();
        (
            U16Image { width: w, height: h, data: ids.into() },
            U16Image { width: w, height: h, data: depth.into() },
            labels,
        )
    }

    fn random_phrases(rng: &mut ChaCha8Rng) -> Vec<String> {
        const WORDS: [&str; 12] =
            ["cup", "mug", "glass", "bottle", "can", "bowl", "tray", "basket", "box", "table", "plate", "bin"];
        (0..rng.random_range(1..11))
            .map(|_| {
                let noun = WORDS[rng.random_range(0..WORDS.len())];
                match rng.random_range(0..3) {
                    0 => noun.to_owned(),
                    1 => format!("the red {noun}"),
                    _ => format!("blue {noun}"),
                }
            })
            .collect()
    }

    #[test]
    fn instance_stats_match_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for case in 0..400 {
            let (w, h) = if case % 50 == 0 { (640, 480) } else { (rng.random_range(1..70), rng.random_range(1..50)) };
            let (ids, depth, _) = random_scene(&mut rng, w, h);
            for d in [Some(&depth), None] {
                let new = instance_stats(&ids, d);
                let old = old::instance_stats(&ids, d);
                assert_eq!(new.stats.len(), old.len(), "case {case}");
                for (id, st) in &old {
                    assert_eq!(new.get(*id), Some(st), "case {case} id {id} depth {}", d.is_some());
                }
                assert_eq!(new.get(0), None, "case {case}");
            }
        }
    }

    #[test]
    fn segment_sync_matches_the_reference() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let mut candidates = 0usize;
        for case in 0..300 {
            let (w, h) = if case % 60 == 0 { (640, 480) } else { (rng.random_range(1..90), rng.random_range(1..70)) };
            let (ids, depth, labels) = random_scene(&mut rng, w, h);
            let phrases = random_phrases(&mut rng);
            let mut noise = SimNoise { seed: rng.random(), ..SimNoise::default() };
            match case % 6 {
                0 => {}
                1 => noise.jitter_px = 3,
                2 => noise = SimNoise::off(),
                3 => {
                    noise.ghost_rate = 0.5;
                    noise.boundary_flip = 0.5;
                    noise.min_area_px = 5;
                }
                4 => {
                    noise.jitter_px = 0;
                    noise.boundary_flip = 0.0;
                    noise.miss_base = 0.3;
                }
                _ => {
                    noise.jitter_px = 2;
                    noise.min_area_px = 0;
                    noise.lookalike_rate = 1.0;
                }
            }
            let seg = SimSegmenter::new(noise, 0.3);
            let input = SegmentInput {
                size: (w, h),
                image: None,
                phrases: &phrases,
                score_threshold: [0.0, 0.1, 0.5][case % 3],
                instance_ids: Some(&ids),
                labels: &labels,
                stamp_nanos: rng.random(),
                depth: rng.random_bool(0.7).then_some(&depth),
            };
            let (new, old) = (seg.segment_sync(&input), old::segment_sync(&seg, &input));
            let (Ok(new), Ok(old)) = (new, old) else { panic!("case {case}: an error") };
            assert_eq!(new, old, "case {case}");
            for (a, b) in new.iter().zip(&old) {
                for (x, y) in a.candidates.iter().zip(&b.candidates) {
                    assert_eq!(x.score.to_bits(), y.score.to_bits(), "case {case}");
                    assert_eq!(x.mask.raw(), y.mask.raw(), "case {case}");
                }
                candidates += a.candidates.len();
            }
        }
        assert!(candidates > 300, "only {candidates} candidates compared");
    }
    fn label(id: u16, cat: &str, phrases: &[&str]) -> Label {
        Label { id, category: cat.to_owned(), phrases: phrases.iter().map(|s| (*s).to_owned()).collect() }
    }

    #[test]
    fn phrase_matching_levels() {
        let l = SimNoise::default().lookalikes;
        let red = label(1, "cup", &["red cup", "cup"]);
        let blue = label(2, "cup", &["blue cup"]);
        let mug = label(3, "mug", &["mug"]);
        assert_eq!(match_level("red cup", &red, &l), Some(MatchLevel::Exact));
        assert_eq!(match_level("red cup", &blue, &l), Some(MatchLevel::Category));
        assert_eq!(match_level("red cup", &mug, &l), Some(MatchLevel::Lookalike));
        assert_eq!(match_level("table", &mug, &l), None);
        assert_eq!(normalise_phrase("  The  Red   Cup "), "red cup");
    }
}

//! GroundingService and SegmenterService contracts once issue 4 landed: a
//! synthetic frame grounds to a workspace state with the target handle,
//! Reset answers OK, the segmenter answers per phrase in order with RLE masks
//! of the image's size, and bad input answers INVALID_ARGUMENT naming the
//! field. (Mirrors `services/grounding/tests/grounding/service.rs`.)

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_proto::v1 as pb;
use cybo_proto::v1::grounding_service_client::GroundingServiceClient;
use cybo_proto::v1::segmenter_service_client::SegmenterServiceClient;
use tonic::Code;

/// A 64×48 frame seen from 1 m straight down: a 20×16 px "cup" (id 1) on
/// the floor (z = 0 in the world), on a background 0.2 m lower.
pub(crate) fn frame() -> pb::RgbdFrame {
    let (w, h) = (64u32, 48u32);
    let mut depth = Vec::new();
    let mut ids = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let cup = (20..40).contains(&u) && (16..32).contains(&v);
            depth.extend_from_slice(&(if cup { 1000u16 } else { 1200 }).to_le_bytes());
            ids.extend_from_slice(&(u16::from(cup)).to_le_bytes());
        }
    }
    let img = |enc: pb::ImageEncoding, data: Vec<u8>| pb::Image {
        width: w,
        height: h,
        encoding: enc as i32,
        data: data.into(),
    };
    pb::RgbdFrame {
        stamp: Some(pb::Stamp { nanos: 1 }),
        intrinsics: Some(pb::CameraIntrinsics { width: w, height: h, fx: 600.0, fy: 600.0, cx: 32.0, cy: 24.0 }),
        camera_pose: Some(pb::Pose {
            position: Some(pb::Vec3 { x: 0.0, y: 0.0, z: 1.0 }),
            // optical z along world −z
            orientation: Some(pb::Quat { w: 0.0, x: 1.0, y: 0.0, z: 0.0 }),
        }),
        rgb: Some(img(pb::ImageEncoding::Rgb8, vec![128; (w * h * 3) as usize])),
        depth: Some(img(pb::ImageEncoding::DepthU16Mm, depth)),
        instance_ids: Some(img(pb::ImageEncoding::InstanceU16, ids)),
        labels: vec![pb::InstanceLabel { id: 1, category: "cup".into(), phrases: vec!["cup".into()] }],
    }
}

pub(crate) fn request(frame: pb::RgbdFrame) -> pb::GroundRequest {
    pb::GroundRequest {
        session_id: "t".into(),
        observation: Some(pb::Observation { stamp: frame.stamp, frame: Some(frame), robot: None }),
        queries: vec![pb::EntityQuery {
            r#ref: "obj_1".into(),
            phrase: "cup".into(),
            role: pb::EntityRole::Target as i32,
            ..Default::default()
        }],
    }
}

#[tokio::test]
async fn ground_segment_reset_and_invalid_arguments() -> anyhow::Result<()> {
    let server = start(ServiceKind::Grounding).await?;
    let channel = server.channel.clone();
    let mut g = GroundingServiceClient::new(channel.clone());
    let resp = g.ground(request(frame())).await?.into_inner();
    let ws = resp.workspace.ok_or_else(|| anyhow::anyhow!("no workspace"))?;
    let cup = ws.objects.iter().find(|o| o.r#ref == "obj_1").ok_or_else(|| anyhow::anyhow!("no cup"))?;
    let c = cup.centroid.ok_or_else(|| anyhow::anyhow!("no centroid"))?;
    assert!(c.z.abs() < 0.01 && (c.x + 0.0042).abs() < 0.01 && (c.y - 0.0008).abs() < 0.01, "{c:?}");
    assert_eq!(resp.target.map(|t| t.r#ref), Some("obj_1".to_owned()));
    g.reset(pb::ResetGroundingRequest { session_id: "t".into(), refs: vec![] }).await?;

    let bad: Vec<(GroundMutation, &str)> = vec![
        (Box::new(|r| r.observation = None), "observation"),
        (Box::new(|r| r.queries.clear()), "queries"),
        (Box::new(|r| r.queries[0].phrase = " ".into()), "queries[0].phrase"),
        (
            Box::new(|r| frame_of(r).intrinsics.as_mut().map_or((), |k| k.fx = f64::NAN)),
            "observation.frame.intrinsics.fx",
        ),
        (Box::new(|r| frame_of(r).intrinsics.as_mut().map_or((), |k| k.fy = 0.0)), "observation.frame.intrinsics.fy"),
        (Box::new(|r| frame_of(r).depth.as_mut().map_or((), |d| d.width = 32)), "observation.frame.depth.width"),
        (
            Box::new(|r| frame_of(r).depth.as_mut().map_or((), |d| d.data.truncate(d.data.len().saturating_sub(1)))),
            "observation.frame.depth.data",
        ),
        (Box::new(|r| frame_of(r).depth.as_mut().map_or((), |d| d.encoding = 42)), "observation.frame.depth.encoding"),
        (Box::new(|r| frame_of(r).rgb.as_mut().map_or((), |d| d.encoding = 0)), "observation.frame.rgb.encoding"),
        (
            Box::new(|r| frame_of(r).instance_ids.as_mut().map_or((), |d| d.height = 47)),
            "observation.frame.instance_ids.width",
        ),
    ];
    for (mutate, field) in bad {
        let mut req = request(frame());
        mutate(&mut req);
        let err = g.ground(req).await.err().ok_or_else(|| anyhow::anyhow!("{field}: accepted"))?;
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(err.message().contains(&format!("`{field}`")), "{field}: {}", err.message());
    }

    let mut s = SegmenterServiceClient::new(channel.clone());
    let f = frame();
    let seg = pb::SegmentRequest {
        image: f.rgb.clone(),
        phrases: vec!["cup".into(), "plate".into()],
        score_threshold: 0.0,
        instance_ids: f.instance_ids.clone(),
        labels: f.labels.clone(),
        stamp: f.stamp,
    };
    let out = s.segment(seg.clone()).await?.into_inner();
    assert_eq!(out.results.iter().map(|r| r.phrase.as_str()).collect::<Vec<_>>(), ["cup", "plate"]);
    assert!(!out.results[0].candidates.is_empty());
    let rle = out.results[0].candidates[0].mask.as_ref().ok_or_else(|| anyhow::anyhow!("no mask"))?;
    assert_eq!(rle.counts.iter().map(|&c| u64::from(c)).sum::<u64>(), 64 * 48);
    for (mutate, field) in [
        (Box::new(|r: &mut pb::SegmentRequest| r.phrases.clear()) as Box<dyn Fn(&mut pb::SegmentRequest)>, "phrases"),
        (Box::new(|r: &mut pb::SegmentRequest| r.phrases[1] = String::new()), "phrases[1]"),
        (Box::new(|r: &mut pb::SegmentRequest| r.image = None), "image"),
        (Box::new(|r: &mut pb::SegmentRequest| r.score_threshold = f64::NAN), "score_threshold"),
        (Box::new(|r: &mut pb::SegmentRequest| r.instance_ids = None), "instance_ids"),
    ] {
        let mut req = seg.clone();
        mutate(&mut req);
        let err = s.segment(req).await.err().ok_or_else(|| anyhow::anyhow!("{field}: accepted"))?;
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(err.message().contains(&format!("`{field}`")), "{field}: {}", err.message());
    }
    drop((g, s, channel));
    server.stop().await
}

/// A change that spoils a request.
type GroundMutation = Box<dyn Fn(&mut pb::GroundRequest)>;

fn frame_of(r: &mut pb::GroundRequest) -> &mut pb::RgbdFrame {
    match r.observation.as_mut().and_then(|o| o.frame.as_mut()) {
        Some(f) => f,
        None => unreachable!("the request has a frame"),
    }
}

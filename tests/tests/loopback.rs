//! The test support itself, and the wire format over a real Zenoh router on loopback.

// Outside #[test] functions too, a test or benchmark should stop loudly at the first surprise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use mvsa_proto::keys::CamPrefix;
use mvsa_proto::{CameraId, DecodeLimits, Frame, RgbEncoding, decode_frame, encode_frame};
use mvsa_tests::{
    STEP_TIMEOUT, TestRouter, close_session, eventually, init_tracing, try_within, within,
};
use zenoh::sample::SampleKind;

fn frame(camera: &CameraId, seq: u64) -> Frame {
    Frame {
        camera: camera.clone(),
        seq,
        capture_ns: 1_000 + seq,
        width: 4,
        height: 2,
        rgb_encoding: RgbEncoding::RawRgb8,
        rgb: (0..24).map(|i| i as u8 ^ seq as u8).collect(),
        depth: None,
        intrinsics: None,
    }
}

async fn frames_cross_the_router(router: &TestRouter) -> anyhow::Result<()> {
    let publisher = router.client().await?;
    let subscriber = router.client().await?;
    let prefix = CamPrefix::default();
    let camera = CameraId::new("front")?;
    let sub = subscriber
        .declare_subscriber(prefix.all())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    // Publish until the subscription has propagated, then check what arrives.
    let mut seq = 0;
    let first = within(STEP_TIMEOUT, "first frame", async {
        loop {
            publisher
                .put(
                    prefix.frame(&camera),
                    encode_frame(&frame(&camera, seq)).unwrap(),
                )
                .await
                .unwrap();
            seq += 1;
            if let Ok(Some(sample)) =
                tokio::time::timeout(Duration::from_millis(50), sub.recv_async())
                    .await
                    .map(Result::ok)
            {
                return sample;
            }
        }
    })
    .await?;
    assert_eq!(prefix.parse_frame(first.key_expr().as_str())?, camera);
    let decoded = decode_frame(&first.payload().to_bytes(), &DecodeLimits::default())?;
    assert_eq!(decoded, frame(&camera, decoded.seq));

    close_session(publisher).await?;
    close_session(subscriber).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_cross_a_unix_socket_router() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    frames_cross_the_router(&router).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frames_cross_a_tcp_router() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start_tcp().await?;
    assert!(router.endpoint().starts_with("tcp/127.0.0.1:"));
    frames_cross_the_router(&router).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn liveliness_token_comes_and_goes() -> anyhow::Result<()> {
    init_tracing();
    let router = TestRouter::start().await?;
    let watcher = router.client().await?;
    let camera_host = router.client().await?;
    let prefix = CamPrefix::default();
    let camera = CameraId::new("side")?;

    let sub = watcher
        .liveliness()
        .declare_subscriber(prefix.all_liveliness())
        // Tokens declared before the subscription reached the router are reported too.
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let token = camera_host
        .liveliness()
        .declare_token(prefix.liveliness(&camera))
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let put = try_within(STEP_TIMEOUT, "token appears", sub.recv_async()).await?;
    assert_eq!(put.kind(), SampleKind::Put);
    assert_eq!(prefix.parse_liveliness(put.key_expr().as_str())?, camera);

    // Closing the host's session withdraws the token.
    drop(token);
    close_session(camera_host).await?;
    let gone = try_within(STEP_TIMEOUT, "token disappears", sub.recv_async()).await?;
    assert_eq!(gone.kind(), SampleKind::Delete);

    close_session(watcher).await?;
    router.close().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn timeouts_fail_with_what_was_awaited() {
    let err = within(
        Duration::from_millis(10),
        "a thing that never happens",
        std::future::pending::<()>(),
    )
    .await
    .unwrap_err();
    assert!(err.to_string().contains("a thing that never happens"));
    let err = eventually(Duration::from_millis(50), "never true", || None::<()>)
        .await
        .unwrap_err();
    assert!(err.to_string().contains("never true"));
}

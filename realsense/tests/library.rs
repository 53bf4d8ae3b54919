//! Loading librealsense from the project cache and talking to it with no camera attached, as on
//! CI. Skipped with a notice when the cache is absent, unless `MVSA_REQUIRE_REALSENSE=1`.

use std::path::Path;

use mvsa_realsense::{API_VERSION, Error, Library, LookupEnv, SETUP_COMMAND, StreamRequest};

/// The library from the cache (or `REALSENSE_DYLIB_PATH`), or `None` when it is not there.
fn cached() -> Option<Library> {
    let env = LookupEnv::from_process();
    let present =
        env.dylib_path.as_deref().is_some_and(Path::is_file) || env.cache_path().is_file();
    let required = std::env::var("MVSA_REQUIRE_REALSENSE").is_ok_and(|v| v == "1");
    if !present && !required {
        println!(
            "skipped: librealsense is not in the cache ({}); run `{SETUP_COMMAND}`",
            env.cache_path().display()
        );
        return None;
    }
    Some(Library::load_with(None, &env).unwrap_or_else(|e| panic!("load librealsense: {e}")))
}

#[test]
fn loads_and_reports_its_version() {
    let Some(lib) = cached() else { return };
    let version = lib.api_version().expect("rs2_get_api_version");
    assert_eq!(version, API_VERSION, "library at {}", lib.path());
}

#[test]
fn enum_values_match_the_library() {
    let Some(lib) = cached() else { return };
    assert_eq!(
        lib.enum_names(),
        [
            "Depth",
            "Color",
            "Z16",
            "RGB8",
            "Name",
            "Serial Number",
            "Depth Sensor"
        ]
    );
}

#[test]
fn context_sees_no_device_and_pipeline_says_so() {
    let Some(lib) = cached() else { return };
    let ctx = lib.context().expect("rs2_create_context");
    assert_eq!(ctx.devices().expect("query devices"), []);
    let request = StreamRequest {
        serial: None,
        width: 640,
        height: 480,
        fps: 30,
    };
    let err = ctx.start(&request).expect_err("no camera here");
    assert!(matches!(err, Error::NoDevice), "{err}");
    assert_eq!(err.to_string(), "no RealSense device found");
    let err = ctx
        .start(&StreamRequest {
            serial: Some("123456789012".into()),
            ..request
        })
        .expect_err("no camera here");
    assert!(matches!(err, Error::NoDevice), "{err}");
}

#[test]
fn missing_library_names_paths_and_setup() {
    let tmp = tempfile::tempdir().expect("temp dir");
    let dir = tmp.path().to_path_buf();
    let env = LookupEnv {
        dylib_path: None,
        cache_dir: Some(dir.clone()),
    };
    match Library::load_with(None, &env) {
        // A system-wide librealsense would be found by name; nothing more to check then.
        Ok(lib) => println!("skipped: a system librealsense was found: {}", lib.path()),
        Err(e) => {
            let msg = e.to_string();
            assert!(matches!(e, Error::NotFound { .. }), "{msg}");
            assert!(msg.contains(SETUP_COMMAND), "{msg}");
            assert!(msg.contains("REALSENSE_DYLIB_PATH"), "{msg}");
            let cache = dir.join("realsense").join(mvsa_realsense::LIBRARY_FILE);
            assert!(msg.contains(&cache.display().to_string()), "{msg}");
            assert!(msg.contains("librealsense2.so.2.59"), "{msg}");
        }
    }
    let given = dir.join("nope/librealsense2.so");
    let err = Library::load_with(Some(&given), &env).expect_err("missing file");
    let msg = err.to_string();
    assert!(matches!(err, Error::GivenPathMissing { .. }), "{msg}");
    assert!(
        msg.contains(SETUP_COMMAND) && msg.contains(&given.display().to_string()),
        "{msg}"
    );
}

#[test]
fn a_file_that_is_not_librealsense_is_refused() {
    let tmp = tempfile::tempdir().expect("temp dir");
    let fake = tmp.path().join("librealsense2.so.2.59.1");
    std::fs::write(&fake, b"not a library").expect("write");
    let err = Library::load_with(Some(&fake), &LookupEnv::default()).expect_err("not elf");
    assert!(matches!(err, Error::Load { .. }), "{err}");
    assert!(
        err.to_string().contains(&fake.display().to_string()),
        "{err}"
    );
}

//! Any bytes as a frame payload on `cams/<camera>/rgbd`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| mvsa_fuzz::intake(data));

//! Well-formed frames around arbitrary image payloads: the fuzzer's bytes become the RGB and
//! depth images of a frame of a size it picks, so they reach the JPEG and PNG decoders past the
//! wire's header checks.
#![no_main]

use mvsa_fuzz::frame_from_parts;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Some(bytes) = frame_from_parts(data) {
        mvsa_fuzz::intake(&bytes);
    }
});

//! Fuzz the evt21 reader: it must never panic, hang or allocate without bound, strict or lenient.
#![no_main]

use libfuzzer_sys::fuzz_target;
use neurochip::trace::Format;

fuzz_target!(|data: &[u8]| {
    let format: Option<Format> = Some(Format::Evt21);
    neurochip_fuzz::drain(data, format);
});

#![no_main]
//! See `rstp_proto::fuzz::wire`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| rstp_proto::fuzz::wire(data));

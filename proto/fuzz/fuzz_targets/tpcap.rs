#![no_main]
//! See `rstp_proto::fuzz::tpcap`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| rstp_proto::fuzz::tpcap(data));

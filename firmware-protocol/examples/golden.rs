//! Prints the golden serial vectors (payload and full wire frame, hex) of the
//! example messages, in the Markdown table format used by README.md.
//!
//! `cargo run -p firmware-protocol --example golden`

#[path = "../tests/common/mod.rs"]
mod common;

use firmware_protocol::{encode_frame, MAX_FRAME_SIZE};

fn main() {
    let mut buf = [0u8; MAX_FRAME_SIZE];
    println!("| direction | message | postcard payload | wire frame |");
    println!("| --- | --- | --- | --- |");
    for (name, msg) in common::host_examples() {
        let payload = postcard::to_slice(&msg, &mut [0u8; 600]).unwrap().to_vec();
        let frame = encode_frame(&msg, &mut buf).unwrap();
        println!(
            "| host→unit | {name} | `{}` | `{}` |",
            common::hex(&payload),
            common::hex(frame)
        );
    }
    for (name, msg) in common::unit_examples() {
        let payload = postcard::to_slice(&msg, &mut [0u8; 600]).unwrap().to_vec();
        let frame = encode_frame(&msg, &mut buf).unwrap();
        println!(
            "| unit→host | {name} | `{}` | `{}` |",
            common::hex(&payload),
            common::hex(frame)
        );
    }
    println!();
    println!("| message | CAN frames (`id#data`, hex) |");
    println!("| --- | --- |");
    for (name, msg) in common::host_examples() {
        let frames = firmware_protocol::can::encode_host(&msg).unwrap();
        println!("| {name} | {} |", can_list(frames.as_slice()));
    }
    for (name, msg) in common::unit_examples() {
        let frames = firmware_protocol::can::encode_unit(&msg).unwrap();
        println!("| {name} | {} |", can_list(frames.as_slice()));
    }
}

/// `id#data` of each frame, separated by spaces (candump style).
pub fn can_list(frames: &[firmware_protocol::CanFrame]) -> String {
    frames
        .iter()
        .map(|f| format!("`{:03x}#{}`", f.id().raw(), common::hex(f.data())))
        .collect::<Vec<_>>()
        .join(" ")
}

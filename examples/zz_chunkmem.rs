use std::collections::BTreeMap;
fn rss() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines().find(|l| l.starts_with("VmRSS")).unwrap().split_whitespace().nth(1).unwrap().parse().unwrap()
}
fn main() {
    let f = std::io::BufWriter::new(std::fs::File::create("/tmp/long/zz.mcap").unwrap());
    let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).chunk_size(Some(1<<20)).create(f).unwrap();
    let mut chans = vec![];
    for i in 0..12 { let s = w.add_schema(&format!("s{i}"), "jsonschema", b"{}").unwrap(); chans.push(w.add_channel(s, &format!("/t{i}"), "json", &BTreeMap::new()).unwrap()); }
    let data = vec![b'1'; 200];
    let mut t = 0u64;
    for k in 0..40000u64 {
        if k == 2000 { eprintln!("after 2000 chunks: {} kB", rss()); }
        for m in 0..100 { let c = chans[m % 12]; t += 1; w.write_to_known_channel(&mcap::records::MessageHeader{channel_id: c, sequence: 0, log_time: t, publish_time: t}, &data).unwrap(); }
        w.flush().unwrap();
    }
    eprintln!("after 40000 chunks: {} kB", rss());
    w.finish().unwrap();
}

//! A `pumpbench` process for the live servers' tests: its stderr read line by line as it
//! comes, waits bounded by [`PATIENCE`], killed when dropped.
#![allow(dead_code)] // each test binary uses the part it needs

use std::{
    io::{BufRead, BufReader, Read},
    process::{Child, Command, Stdio},
    sync::mpsc,
    time::Duration,
};

/// Guards every wait so that a broken server fails the test instead of hanging it.
pub const PATIENCE: Duration = Duration::from_secs(60);

pub struct Proc {
    child: Child,
    lines: mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Proc {
    pub fn spawn(args: &[&str]) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_pumpbench"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start pumpbench");
        let err = child.stderr.take().unwrap();
        let (tx, rx) = mpsc::sync_channel(4096);
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Proc {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// The rest of the first stderr line that starts with `prefix` (or contains it, with
    /// `anywhere`).
    pub fn wait_line(&mut self, pat: &str, anywhere: bool) -> String {
        let hit = |l: &str| {
            if anywhere {
                l.contains(pat).then(|| l.to_string())
            } else {
                l.strip_prefix(pat).map(|r| r.trim().to_string())
            }
        };
        if let Some(r) = self.seen.iter().find_map(|l| hit(l)) {
            return r;
        }
        loop {
            let l = self
                .lines
                .recv_timeout(PATIENCE)
                .unwrap_or_else(|_| panic!("no `{pat}` on stderr; saw {:?}", self.seen));
            self.seen.push(l.clone());
            if let Some(r) = hit(&l) {
                return r;
            }
        }
    }

    pub fn wait_for(&mut self, prefix: &str) -> String {
        self.wait_line(prefix, false)
    }

    pub fn pid(&self) -> String {
        self.child.id().to_string()
    }

    /// Waits (at most PATIENCE) for the exit; the code, stdout and the stderr lines.
    pub fn wait(mut self) -> (Option<i32>, String, Vec<String>) {
        let mut waited = Duration::ZERO;
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait") {
                break s;
            }
            assert!(
                waited < PATIENCE,
                "pumpbench did not exit within {PATIENCE:?}; stderr: {:?}",
                self.seen
            );
            std::thread::sleep(Duration::from_millis(100));
            waited += Duration::from_millis(100);
        };
        let mut out = String::new();
        if let Some(mut o) = self.child.stdout.take() {
            let _ = o.read_to_string(&mut out);
        }
        while let Ok(l) = self.lines.recv_timeout(Duration::from_secs(2)) {
            self.seen.push(l);
        }
        (status.code(), out, std::mem::take(&mut self.seen))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `host:port` of a printed `http://host:port/` URL.
pub fn host_of(url: &str) -> String {
    url.trim_start_matches("http://")
        .split(['/', ' '])
        .next()
        .unwrap()
        .to_string()
}

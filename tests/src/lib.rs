//! Helpers for the multi-process tests in `tests/`: locate the workspace binaries, run them as
//! children that are always reaped, read their announced addresses, and check that no iceoryx2
//! artefact is left behind.

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};

pub mod chaos;
pub mod cluster;

/// A workspace binary (`replay`, `learner`, `actor`) in the target folder of the running test
/// (`target/<profile>/deps/…`) or binary (`target/<profile>/chaos`).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let mut dir = exe.parent().expect("target/<profile>");
    if dir.file_name().is_some_and(|n| n == "deps") {
        dir = dir.parent().expect("target/<profile>/deps");
    }
    let p = dir.join(name);
    assert!(
        p.is_file(),
        "{} is missing: build the workspace binaries first (cargo test --workspace builds them)",
        p.display()
    );
    p
}

/// A child process that is SIGKILLed and reaped on drop unless it already exited.
pub struct Proc {
    child: Option<Child>,
    lines: Receiver<String>,
    /// One message per pipe reader that has reached the end of its pipe.
    drained: Receiver<()>,
    pub log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Proc {
    /// Spawn `cmd` with stdout and stderr captured line by line.
    pub fn spawn(cmd: &mut Command) -> Proc {
        let mut c = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("RUST_BACKTRACE", "0")
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {cmd:?}: {e}"));
        let (tx, rx) = channel();
        let (done_tx, drained) = channel();
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        for r in [
            Box::new(c.stdout.take().unwrap()) as Box<dyn std::io::Read + Send>,
            Box::new(c.stderr.take().unwrap()),
        ] {
            let (tx, log, done) = (tx.clone(), log.clone(), done_tx.clone());
            std::thread::spawn(move || {
                for line in BufReader::new(r).lines().map_while(Result::ok) {
                    log.lock().unwrap().push(line.clone());
                    let _ = tx.send(line);
                }
                let _ = done.send(());
            });
        }
        Proc {
            child: Some(c),
            lines: rx,
            drained,
            log,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: plain kill(2) on our own child.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Wait for a line containing `pat`; returns it. Panics with the log on timeout.
    pub fn wait_line(&self, pat: &str, limit: Duration) -> String {
        let t0 = Instant::now();
        loop {
            let left = limit.saturating_sub(t0.elapsed());
            match self.lines.recv_timeout(left.min(Duration::from_millis(200))) {
                Ok(l) if l.contains(pat) => return l,
                Ok(_) => {}
                Err(_) if t0.elapsed() >= limit => {
                    panic!("no line with {pat:?} within {limit:?}; log:\n{}", self.tail(40))
                }
                Err(_) => {}
            }
        }
    }

    /// Wait until a line containing `pat` is in the log (from either pipe: unlike
    /// [`Proc::wait_line`], it also finds lines already read). Panics with the log on timeout.
    pub fn wait_log(&self, pat: &str, limit: Duration) {
        let t0 = Instant::now();
        while !self.log.lock().unwrap().iter().any(|l| l.contains(pat)) {
            assert!(
                t0.elapsed() < limit,
                "no line with {pat:?} within {limit:?}; log:\n{}",
                self.tail(40)
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn tail(&self, n: usize) -> String {
        let l = self.log.lock().unwrap();
        l[l.len().saturating_sub(n)..].join("\n")
    }

    pub fn alive(&mut self) -> bool {
        self.child.as_mut().is_some_and(|c| c.try_wait().unwrap().is_none())
    }

    /// Wait for exit; panics (after killing it) past `limit`.
    pub fn wait(mut self, limit: Duration) -> (std::process::ExitStatus, String) {
        self.reap(limit)
    }

    /// [`Proc::wait`] in place: after it the process is gone (its ports and sockets closed), so a
    /// successor can take its address at once.
    pub fn reap(&mut self, limit: Duration) -> (std::process::ExitStatus, String) {
        let mut c = self.child.take().expect("a process is reaped once");
        let t0 = Instant::now();
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                // Both pipes end once the process (and anything that inherited them) is gone:
                // wait for both readers, so the log holds every line the process wrote.
                for _ in 0..2 {
                    if self.drained.recv_timeout(Duration::from_secs(10)).is_err() {
                        panic!("a pipe of an exited process stayed open 10 s; log:\n{}", self.tail(40));
                    }
                }
                return (st, self.tail(60));
            }
            if t0.elapsed() > limit {
                let _ = c.kill();
                let _ = c.wait();
                panic!("process did not exit within {limit:?}; log:\n{}", self.tail(40));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A fresh temporary folder for one test.
pub fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ubrl-e2e-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// iceoryx2 artefacts on this machine (except the one global management segment iceoryx2 keeps).
pub fn iceoryx2_artefacts() -> BTreeSet<String> {
    replay::ingest::artefacts()
}

/// Assert nothing new is left (cleaning after SIGKILLed nodes first, as the services do).
pub fn assert_no_leftovers(before: &BTreeSet<String>) {
    let left = replay::ingest::leftovers(before, Duration::from_secs(5));
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// A port that was free a moment ago (the process under test binds it right after).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Write the tiny run config the whole-run tests train with (narrow network, early learning) to
/// `dir/run.toml`; returns its path.
pub fn tiny_run_config(dir: &Path) -> PathBuf {
    let p = dir.join("run.toml");
    std::fs::write(
        &p,
        "learning_starts = 300\ncapacity = 20000\nbatch_size = 32\nhidden = 32\n",
    )
    .unwrap();
    p
}

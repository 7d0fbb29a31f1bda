//! The `kugel-worker` binary as an operator starts it. (Being an integration test of
//! this package also makes `cargo test` build the binary that `kugel render` spawns.)

use std::process::Command;
use std::time::{Duration, Instant};

fn worker() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_kugel-worker"));
    c.env_remove("KUGEL_TOKEN");
    c
}

#[test]
fn without_a_token_it_says_how_to_give_one() {
    let out = worker().args(["--connect", "127.0.0.1:9"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("KUGEL_TOKEN") && err.contains("--token-file"), "{err}");
}

#[test]
fn an_unreachable_coordinator_is_given_up_after_the_timeout() {
    let t0 = Instant::now();
    let out = worker()
        .args(["--connect", "127.0.0.1:9", "--connect-timeout", "1"])
        .env(
            "KUGEL_TOKEN",
            "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef",
        )
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(t0.elapsed() < Duration::from_secs(30), "took {:?}", t0.elapsed());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("127.0.0.1:9"), "the error names the address: {err}");
}

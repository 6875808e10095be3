use std::time::Instant;
use prr_tests::*;
#[test]
#[ignore]
fn probe_handoff() {
    let root = root_with_test_model();
    let dir = root.path().join("fetch-the-key/1");
    let model = prr_engine::artifact::load(&dir).unwrap();
    prr_engine::runtime::init().unwrap();
    let mut s = prr_engine::runtime::StackSession::load(&dir, &model, 1).unwrap();
    let obs = observations(1, 1, 27);
    for _ in 0..1000 { s.run(&obs, 1).unwrap(); }
    let t = Instant::now();
    for _ in 0..20000 { s.run(&obs, 1).unwrap(); }
    eprintln!("ort stack batch1: {:?}/call", t.elapsed() / 20000);
    let obs256 = observations(1, 256, 27);
    let t = Instant::now();
    for _ in 0..2000 { s.run(&obs256, 256).unwrap(); }
    eprintln!("ort stack batch256: {:?}/call", t.elapsed() / 2000);
    let t = Instant::now();
    for _ in 0..20000 { model.stack.module_outputs(&obs, 1); }
    eprintln!("plain stack batch1: {:?}/call", t.elapsed() / 20000);
    // handoff round trip through a condvar thread and back
    use std::sync::{Arc, Mutex, Condvar};
    let pair = Arc::new((Mutex::new((false, false)), Condvar::new()));
    let p2 = pair.clone();
    std::thread::spawn(move || loop {
        let (m, c) = &*p2;
        let mut g = m.lock().unwrap();
        while !g.0 { g = c.wait(g).unwrap(); }
        g.0 = false; g.1 = true; c.notify_all();
    });
    let t = Instant::now();
    let n = 20000;
    for _ in 0..n {
        let (m, c) = &*pair;
        let mut g = m.lock().unwrap();
        g.0 = true; c.notify_all();
        while !g.1 { g = c.wait(g).unwrap(); }
        g.1 = false;
    }
    eprintln!("condvar ping-pong: {:?}/round trip", t.elapsed() / n);
}

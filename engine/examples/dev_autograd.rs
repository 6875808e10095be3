use tch::{Tensor, Kind, nn};
use std::time::Instant;
fn main() {
    tch::set_num_threads(1);
    let vs = nn::VarStore::new(tch::Device::Cpu);
    let w1 = vs.root().var("w1", &[64, 4], nn::Init::Const(0.01));
    let b1 = vs.root().var("b1", &[64], nn::Init::Const(0.0));
    let w2 = vs.root().var("w2", &[64, 64], nn::Init::Const(0.01));
    let b2 = vs.root().var("b2", &[64], nn::Init::Const(0.0));
    let w3 = vs.root().var("w3", &[2, 64], nn::Init::Const(0.01));
    let b3 = vs.root().var("b3", &[2], nn::Init::Const(0.0));
    let x = Tensor::randn([128, 4], (Kind::Float, tch::Device::Cpu));
    for round in 0..3 {
        let t = Instant::now();
        for _ in 0..200 {
            let h = x.linear(&w1, Some(&b1)).tanh().linear(&w2, Some(&b2)).tanh().linear(&w3, Some(&b3));
            let l = h.square().mean(Kind::Float);
            l.backward();
        }
        println!("round {round}: mlp fwd+bwd {:?}", t.elapsed() / 200);
        let t = Instant::now();
        for _ in 0..200 {
            let mut h = x.linear(&w1, Some(&b1));
            for _ in 0..30 { h = &h * 1.01; }
            h.mean(Kind::Float).backward();
        }
        println!("round {round}: 30 muls fwd+bwd {:?}", t.elapsed() / 200);
        let t = Instant::now();
        for _ in 0..200 {
            let _ = tch::no_grad(|| { let mut h = x.linear(&w1, Some(&b1)); for _ in 0..30 { h = &h * 1.01; } h });
        }
        println!("round {round}: 30 muls no_grad {:?}", t.elapsed() / 200);
    }
}

//! Debug: UBRL decisions in episodes where UBRL collides and the baseline does not.
use learner::policy::Ubrl;
use learner::train::Stage;
use learner::ubrl::UbrlParams;
use sim::{episode_seed, Outcome, Policy};
fn main() {
    let dir = std::env::args().nth(1).unwrap();
    let st = Stage::load(std::path::Path::new(&dir)).unwrap();
    let sc = sim::Scenario::new(st.meta.scenario.clone());
    let mut shown = 0;
    for i in 0..300 {
        let s = episode_seed(0, i);
        let rb = sim::run_episode(&sc, s, &mut sim::Baseline);
        let mut u = Ubrl::new(&st.net, &st.counts, UbrlParams::default());
        let mut ep = sc.episode(s);
        let mut log = Vec::new();
        let out = loop {
            let a = u.act(&mut ep);
            let d = u.last.unwrap();
            let mut o = Vec::new();
            ep.observation(&mut o);
            let q = st.net.q(&o).unwrap();
            let mq: Vec<f32> = (0..8).map(|a| q.iter().map(|h| h[a]).sum::<f32>() / q.len() as f32).collect();
            log.push(format!("t={:.1} a={} rb={} rl={} p={:.1} qrl={:.3} qrb={:.3} v={:.4} n={}/{} ego=({:.1},{:.1}) meanq={:?}", ep.world.time, a, d.a_rb, d.a_rl, d.p_o, d.mean_q_rl, d.mean_q_rb, d.var_q_rl, d.n_rl, d.n_rb, ep.world.ego.x, ep.world.ego.y, mq.iter().map(|x| (x*100.0).round()/100.0).collect::<Vec<_>>()));
            let info = ep.step(a).unwrap();
            if let Some(o) = info.outcome { break o; }
        };
        if out == Outcome::Collision && rb.outcome != Outcome::Collision && shown < 3 {
            shown += 1;
            println!("seed {i}: ubrl {:?} baseline {:?}", out, rb.outcome);
            for l in log.iter().rev().take(12).rev() { println!("  {l}"); }
        }
    }
}

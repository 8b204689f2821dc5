use dataset_gen::sim::{episode::expert_outcomes, ScenarioConfig, ScenarioKind};
fn main() {
    let n: usize = std::env::args().nth(1).map_or(200, |s| s.parse().unwrap());
    let cfg = ScenarioConfig::default();
    for kind in ScenarioKind::ALL {
        let t = std::time::Instant::now();
        let out = expert_outcomes(&cfg, kind, n, 1);
        let fails: Vec<_> = out.iter().filter(|(_, o)| o.failed()).collect();
        let dec: usize = out.iter().map(|(_, o)| o.decisions).sum(); let ends = out.iter().filter(|(_, o)| o.road_end).count();
        println!("{kind:?}: {}/{} failed in {:.1}s, mean decisions {}, road ends {}", fails.len(), n, t.elapsed().as_secs_f64(), dec / n, ends);
        for (s, o) in fails.iter().take(5) { println!("   {s:?} {o:?}"); }
    }
}
#[allow(dead_code)]
fn _unused() {}

use dataset_gen::sim::*;
fn main() {
    let cfg = ScenarioConfig::default();
    for (kind, density) in [
        (ScenarioKind::CarFollowing, Density::High),
        (ScenarioKind::Overtaking, Density::Medium),
        (ScenarioKind::Mixed, Density::High),
    ] {
        let mut ep = Episode::new(
            &cfg,
            EpisodeSpec {
                index: 0,
                seed: 5,
                kind,
                density,
            },
        );
        let n = ep.world.agents.len();
        let mut lcs = 0;
        let mut man = std::collections::BTreeMap::new();
        loop {
            let before: Vec<usize> = ep.world.agents.iter().map(|a| a.target_lane).collect();
            let c = ep.expert_decision();
            *man.entry(format!("{:?}/{:?}", c.maneuver, c.reason)).or_insert(0) += 1;
            let go = ep.advance(c.command());
            lcs += ep
                .world
                .agents
                .iter()
                .zip(&before)
                .filter(|(a, b)| a.target_lane != **b)
                .count();
            if !go {
                break;
            }
        }
        let e = ep.world.ego();
        println!("{kind:?} {density:?}: agents {n}, traffic lane changes {lcs}, traffic collisions {}, ego s {:.0} v {:.1} lane {} outcome {:?}", ep.world.traffic_collisions, e.frenet.s, e.state.v, e.lane(&ep.world.road), ep.outcome);
        println!("   {man:?}");
    }
}

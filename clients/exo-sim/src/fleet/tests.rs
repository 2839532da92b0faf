use super::*;

#[test]
fn devices_spread_their_frames_over_one_period() {
    let mut cfg = FleetConfig::new("127.0.0.1:1", 8, Duration::from_secs(1));
    cfg.frame_samples = 7;
    cfg.rate_hz = 175.0;
    let period = Duration::from_secs_f64(7.0 / 175.0);
    let phases: Vec<Duration> = (0..8).map(|i| frame_phase(i, &cfg)).collect();
    assert_eq!(phases[0], Duration::ZERO);
    for w in phases.windows(2) {
        // Evenly spaced: an eighth of the period apart (to the nanosecond).
        let gap = w[1] - w[0];
        assert!(
            gap.abs_diff(period / 8) < Duration::from_micros(1),
            "{phases:?}"
        );
    }
    assert!(phases[7] < period);
}

#[test]
fn the_default_frame_is_the_hop_up_to_five() {
    use clap::Parser;
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        fleet: FleetArgs,
    }
    let frame = |args: &[&str]| {
        let cli = Cli::try_parse_from(std::iter::once("fleet").chain(args.iter().copied()))
            .expect("valid arguments");
        cli.fleet.config().expect("valid config").frame_samples
    };
    assert_eq!(frame(&["--hop", "1"]), 1);
    assert_eq!(frame(&["--hop", "3"]), 3);
    assert_eq!(frame(&["--hop", "10"]), 5);
    assert_eq!(frame(&["--hop", "1", "--frame", "5"]), 5);
}

#[test]
fn a_fleet_numbers_its_devices_from_its_first() {
    use clap::Parser;
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        fleet: FleetArgs,
    }
    let config = |args: &[&str]| {
        Cli::try_parse_from(std::iter::once("fleet").chain(args.iter().copied()))
            .map(|cli| cli.fleet.config().expect("valid config"))
    };
    let ids = |cfg: &FleetConfig| {
        (0..cfg.devices)
            .map(|i| cfg.device_id(i))
            .collect::<Vec<_>>()
    };
    let first = config(&["--devices", "2"]).expect("valid arguments");
    assert_eq!(ids(&first), ["exo-001", "exo-002"]);
    let second = config(&["--devices", "2", "--first-device", "33"]).expect("valid arguments");
    assert_eq!(ids(&second), ["exo-033", "exo-034"]);
    // Its devices' boxes follow their own ids.
    let boxes = config(&[
        "--server",
        "127.0.0.1:1,127.0.0.1:2",
        "--first-device",
        "33",
    ])
    .expect("valid arguments");
    for i in 0..boxes.devices {
        assert_eq!(
            boxes.server_order(i),
            exogate_client::rendezvous_order(&device_id(32 + i), &boxes.endpoints())
                .into_iter()
                .map(|k| boxes.endpoints()[k].clone())
                .collect::<Vec<_>>()
        );
    }
    assert!(
        config(&["--first-device", "0"]).is_err(),
        "ids start at exo-001"
    );
}

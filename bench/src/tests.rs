use super::*;

#[test]
fn rank_is_integer_ceiling_at_least_one() {
    assert_eq!(rank(500_000, 10), 5);
    assert_eq!(rank(500_000, 11), 6);
    assert_eq!(rank(990_000, 100), 99); // 0.99·100 in floats is 99.00000000000001
    assert_eq!(rank(999_900, 40_000), 39_996);
    assert_eq!(rank(999_900, 40_001), 39_997);
    assert_eq!(rank(0, 7), 1);
    assert_eq!(rank(1_000_000, 7), 7);
    assert_eq!(rank(500_000, 0), 0);
}

#[test]
fn percentile_smallest_value_reaching_rank() {
    let mut h = UsHist::with_bins(100);
    for v in [10, 10, 11, 12, 12, 12, 13, 20, 50, 99] {
        h.record(v);
    }
    assert_eq!(h.total(), 10);
    assert_eq!(h.percentile(500_000), Some(Quantile::Exact(12))); // rank 5
    assert_eq!(h.percentile(200_000), Some(Quantile::Exact(10))); // rank 2
    assert_eq!(h.percentile(210_000), Some(Quantile::Exact(11))); // rank 3
    assert_eq!(h.percentile(900_000), Some(Quantile::Exact(50))); // rank 9
    assert_eq!(h.percentile(1_000_000), Some(Quantile::Exact(99)));
    assert_eq!(UsHist::with_bins(5).percentile(500_000), None);
}

#[test]
fn percentile_counts_overflow_above_the_range() {
    let mut h = UsHist::with_bins(100);
    for _ in 0..90 {
        h.record(20);
    }
    for v in [150, 200, 300, 400, 500, 600, 700, 800, 900, 5000] {
        h.record(v);
    }
    assert_eq!(h.overflow, 10);
    assert_eq!(h.percentile(900_000), Some(Quantile::Exact(20)));
    assert_eq!(h.percentile(990_000), Some(Quantile::AtLeast(100)));
    assert_eq!(h.percentile(1_000_000), Some(Quantile::Exact(5000)));
    h.max_us = None;
    assert_eq!(h.percentile(1_000_000), Some(Quantile::AtLeast(100)));
}

#[test]
fn count_at_least_includes_overflow() {
    let mut h = UsHist::with_bins(600);
    for v in [5, 99, 100, 101, 499, 500, 599, 600, 10_000] {
        h.record(v);
    }
    assert_eq!(h.count_at_least(100), Some(7));
    assert_eq!(h.count_at_least(500), Some(4));
    assert_eq!(h.count_at_least(600), Some(2));
    assert_eq!(h.count_at_least(700), None);
    assert_eq!(h.count_at_least(20_000), Some(0)); // max 10 000
}

const CT_JSON: &str = r#"{
  "file_version": 1,
  "cmdline:": "cyclictest -m -p 85 -i 500 -h 50 -q -D 2 -a 0 --json=/tmp/ct.json",
  "rt_test_version:": "2.40",
  "num_threads": 1,
  "resolution_in_ns": 0,
  "thread": {
"0": {
  "histogram": { "4": 2, "5": 15, "6": 251, "49": 2 },
  "cycles": 290,
  "min": 4,
  "max": 6155,
  "avg": 41.76,
  "cpu": 0,
  "node": 0
}
  }
}"#;

#[test]
fn cyclictest_json_overflow_is_cycles_minus_bins() {
    let t = parse_cyclictest_json(CT_JSON, 50).unwrap();
    assert_eq!(t.len(), 1);
    let t = &t[0];
    assert_eq!((t.cycles, t.min_us, t.max_us, t.cpu), (290, 4, 6155, Some(0)));
    assert_eq!(t.hist.bins[6], 251);
    assert_eq!(t.hist.overflow, 290 - 270);
    assert_eq!(t.hist.total(), 290);
    assert_eq!(t.hist.percentile(500_000), Some(Quantile::Exact(6)));
    assert_eq!(t.hist.percentile(1_000_000), Some(Quantile::Exact(6155)));
    assert_eq!(t.hist.percentile(990_000), Some(Quantile::AtLeast(50)));
    assert!(parse_cyclictest_json(CT_JSON, 10).is_err()); // bin 49 outside -h 10
    assert!(parse_cyclictest_json("{}", 10).is_err());
}

#[test]
fn cyclictest_histfile_two_threads() {
    let text = "# Histogram\n000000 000000\t000000\n000001 000003\t000001\n000002 000001\t000004\n\
                # Total: 000000004 000000005\n# Min Latencies: 00001 00001\n# Avg Latencies: 00001 00002\n\
                # Max Latencies: 00002 00900\n# Histogram Overflows: 00000 00002\n\
                # Histogram Overflow at cycle number:\n# Thread 0:\n# Thread 1: 00010 00020\n";
    let h = parse_cyclictest_histfile(text, false).unwrap();
    assert_eq!(h.len(), 2);
    assert_eq!(h[0].bins, vec![0, 3, 1]);
    assert_eq!(h[1].bins, vec![0, 1, 4]);
    assert_eq!((h[1].overflow, h[1].max_us, h[1].min_us), (2, Some(900), Some(1)));
    assert_eq!(h[1].total(), 7);
    assert_eq!(h[1].percentile(1_000_000), Some(Quantile::Exact(900)));
    assert_eq!(h[0].percentile(500_000), Some(Quantile::Exact(1)));
    let hs = parse_cyclictest_histfile(text, true).unwrap();
    assert_eq!(hs.len(), 1);
}

const HGRM: &str = "       Value     Percentile TotalCount 1/(1-Percentile)

   3.309 0.000000000000          1           1.00
  41.023 0.100000000000          9           1.11
  62.239 0.200000000000         10           1.25
 213.119 0.500000000000         30           2.00
 755.199 0.900000000000         40          10.00
1431.551 0.989062500000          8          91.43
1454.079 0.990625000000          1         106.67
2344.959 0.999804687500          1        5120.00
2344.959 1.000000000000          0 
#[Mean    =      296.649, StdDeviation   =      312.820]
#[Max     =     2344.959, Total count    =          100]
#[Buckets =           24, SubBuckets     =        25600]
";

#[test]
fn hgrm_rows_and_footer() {
    let h = parse_hgrm(HGRM, false).unwrap();
    assert_eq!(h.rows.len(), 9);
    assert_eq!(h.rows[0].value_ns, 3309);
    assert_eq!(h.rows[4].cum, 90);
    assert_eq!(h.total(), 100);
    assert_eq!(h.total_count, Some(100));
    assert_eq!(h.max_ns, Some(2_344_959));
    // a footer that disagrees with the rows is an error
    assert!(parse_hgrm(&HGRM.replace("=          100]", "=          101]"), false).is_err());
}

#[test]
fn hgrm_cumulative_column_variant() {
    let text = "1.000 0.0 1\n2.000 0.5 5\n3.000 1.0 10\n#[Max     =        3.000, Total count    =           10]\n";
    let h = parse_hgrm(text, true).unwrap();
    assert_eq!(h.rows.iter().map(|r| r.step).collect::<Vec<_>>(), vec![1, 4, 5]);
    assert!(parse_hgrm("1.0 0.0 5\n2.0 0.5 3\n", true).is_err());
}

#[test]
fn hgrm_bracket_exact_at_ticks_bracketed_between() {
    let h = parse_hgrm(HGRM, false).unwrap();
    assert_eq!(h.bracket_us(500_000), Some((213, 213))); // the p50 tick, rank 50 = cum 50
    assert_eq!(h.bracket_us(900_000), Some((755, 755)));
    assert_eq!(h.bracket_us(1_000_000), Some((2344, 2344)));
    // p99: rank 99, between the 0.989 row (cum 98) and the 0.9906 row (cum 99)
    assert_eq!(h.bracket_us(990_000), Some((1431, 1454)));
    // p99.9: rank 100 (ceil 99.9): the max row
    assert_eq!(h.bracket_us(999_000), Some((1454, 2344)));
    assert_eq!(parse_hgrm("", false).unwrap().bracket_us(500_000), None);
}

#[test]
fn app_quantile_prefers_summary_inside_bracket() {
    assert_eq!(resolve_app_quantile(Some(1_449_983), (1431, 1454)), (1449, AppSource::HdrSummary));
    assert_eq!(resolve_app_quantile(Some(2_000_000), (1431, 1454)), (1454, AppSource::HgrmUpper));
    assert_eq!(resolve_app_quantile(None, (10, 12)), (12, AppSource::HgrmUpper));
}

#[test]
fn ratio_excess_median_range() {
    assert_eq!(ratio(30, 20), Some(1.5));
    assert_eq!(ratio(30, 0), None);
    assert_eq!(excess(18, 20), -2);
    assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
    assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
    assert_eq!(median(&[f64::NAN, 1.0]), Some(1.0));
    assert_eq!(median(&[]), None);
    assert_eq!(range(&[2.0, 0.5, 3.0]), Some((0.5, 3.0)));
    assert_eq!(range(&[]), None);
}

#[test]
fn ct_missed_releases() {
    assert_eq!(ct_expected_cycles(20, 500), 40_000);
    assert_eq!(ct_missed(40_000, 39_400), 600);
    assert_eq!(ct_missed(40_000, 40_002), -2);
}

#[test]
fn plan_interleaves_triggers_and_swaps_cpu_per_pair() {
    use Compared::*;
    use Trigger::*;
    assert_eq!(
        plan_windows(5, &[Time, Event]),
        vec![(Time, Plant), (Event, Plant), (Time, SensorReader), (Event, SensorReader), (Time, Plant)]
    );
    assert_eq!(plan_windows(3, &[Event]), vec![(Event, Plant), (Event, SensorReader), (Event, Plant)]);
}

const CFG: &str = "# comment\n[pipeline]\nperiod_us = 500          # 2 kHz\ntrigger = \"time\"         # est\nout_dir = \"runs\"\n\n\
                   [stages.plant]\ncore = 0\npriority = 85\n\n[stages.controller]\ncore = 1\npriority = 78\ntrigger = \"time\"\n";

#[test]
fn set_trigger_rewrites_pipeline_and_stage_overrides() {
    let s = set_trigger(CFG, Trigger::Event);
    assert!(s.contains("trigger = \"event\"  # est\n"), "{s}");
    assert!(!s.contains("\"time\""), "{s}");
    assert_eq!(s.matches("trigger = \"event\"").count(), 2);
    assert!(s.contains("period_us = 500          # 2 kHz\n"));
    assert_eq!(set_trigger(&s, Trigger::Time).replace("\"time\"  # est", "\"time\"         # est"), CFG);
}

#[test]
fn set_trigger_inserts_when_missing() {
    let s = set_trigger("[pipeline]\nperiod_us = 500\n\n[stages.plant]\ncore = 0\n", Trigger::Event);
    assert_eq!(s, "[pipeline]\nperiod_us = 500\ntrigger = \"event\"\n\n[stages.plant]\ncore = 0\n");
    let s = set_trigger("# only\n[stages.plant]\ncore = 0\n", Trigger::Time);
    assert_eq!(s, "# only\n[pipeline]\ntrigger = \"time\"\n\n[stages.plant]\ncore = 0\n");
    let s = set_trigger("[stages.plant]\ncore = 0\n[pipeline]\n", Trigger::Time);
    assert_eq!(s, "[stages.plant]\ncore = 0\n[pipeline]\ntrigger = \"time\"\n");
}

#[test]
fn toml_get_int_reads_section_keys() {
    assert_eq!(toml_get_int(CFG, "stages.plant", "priority"), Some(85));
    assert_eq!(toml_get_int(CFG, "stages.controller", "core"), Some(1));
    assert_eq!(toml_get_int(CFG, "pipeline", "period_us"), Some(500));
    assert_eq!(toml_get_int(CFG, "stages.sensor-reader", "core"), None);
    assert_eq!(toml_get_int("[a]\nx = 1_000 # c\n", "a", "x"), Some(1000));
}

#[test]
fn report_json_fields() {
    use backdrive_report::{Counters, PlantExtra, RtOutcome, StageCommon, StageReport as Stage, Summary};
    let mut rep = Report {
        cycles: 6146,
        duration_s: 3.0,
        period_ns: 500000,
        plant_observed_misses: Some(2932),
        plant: Some(PlantExtra {
            plant_observed_miss_events: 1188,
            plant_observed_longest_burst: 18,
            ..Default::default()
        }),
        ..Default::default()
    };
    let mut plant = StageCommon {
        core: Some(0),
        priority: Some(85),
        trigger: Some(backdrive_report::Trigger::Time),
        counters: Counters {
            cycles: 4950,
            missed_releases: 1196,
            miss_events: 999,
            wakeups_over_100us: 3293,
            wakeups_over_period: 977,
            ..Default::default()
        },
        rt_setup: RtOutcome {
            affinity: Some(Ok(())),
            sched_fifo: Some(Ok(())),
            mlockall: Some(Ok(())),
            dma_latency: Some(Ok(())),
        },
        ..Default::default()
    };
    plant.timing.wakeup_latency_ns = Summary {
        count: 4950,
        min: 3308,
        p50: 213119,
        p90: 755199,
        p99: 1449983,
        p999: 2289663,
        p9999: 2344959,
        max: 2344959,
        mean: 0.0,
        saturated: 0,
    };
    rep.stages.plant = Some(Stage { common: plant, extra: Default::default() });
    let recorder = StageCommon {
        rt_setup: RtOutcome { sched_fifo: Some(Err("x".into())), ..Default::default() },
        ..Default::default()
    };
    rep.stages.recorder = Some(Stage { common: recorder, extra: Default::default() });
    let text = rep.to_json_pretty();
    let r = PipelineReport::from_json(&text).unwrap();
    assert_eq!((r.cycles, r.plant_observed_misses, r.plant_observed_miss_events), (6146, 2932, Some(1188)));
    let p = &r.stages["plant"];
    assert_eq!((p.core, p.priority, p.trigger.as_deref()), (Some(0), Some(85), Some("time")));
    assert_eq!((p.missed_releases, p.wakeups_over_100us, p.wakeups_over_period), (1196, 3293, 977));
    assert!(p.rt_ok);
    assert!(!r.stages["recorder"].rt_ok);
    assert_eq!(p.wakeup.unwrap().at_ppm(990_000), Some(1_449_983));
    assert!(PipelineReport::from_json("{}").is_err());
    // a report whose plant wrote no stats
    assert!(PipelineReport::from_json(&Report::default().to_json_pretty()).is_err());
}

#[test]
fn the_bootstrap_interval_brackets_the_mean_and_is_exact_for_constant_data() {
    assert_eq!(bootstrap_mean_interval(&[2.0; 10], 1000, 0.95, 7), Some((2.0, 2.0)));
    assert_eq!(bootstrap_mean_interval(&[], 1000, 0.95, 7), None);
    // 40 differences, half 0 and half 2: mean 1, standard error √(1/40) ≈ 0.158, so the
    // 95 % interval is about 1 ± 0.31
    let xs: Vec<f64> = (0..40).map(|i| if i % 2 == 0 { 0.0 } else { 2.0 }).collect();
    let (lo, hi) = bootstrap_mean_interval(&xs, 4000, 0.95, 7).unwrap();
    assert!((0.6..0.8).contains(&lo) && (1.2..1.4).contains(&hi), "({lo}, {hi})");
    // the same seed gives the same interval
    assert_eq!(bootstrap_mean_interval(&xs, 4000, 0.95, 7), Some((lo, hi)));
}

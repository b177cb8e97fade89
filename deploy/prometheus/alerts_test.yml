# Unit tests of alerts.yml with its real thresholds and `for:` durations, on synthetic series:
#   promtool test rules deploy/prometheus/alerts_test.yml
# (run by deploy/test_prometheus.sh). Times are minutes after the start of the series.
rule_files:
  - alerts.yml
evaluation_interval: 30s
tests:
  # Kink: "a" sits at 0.6 from the start, "b" at 0.4 (below the threshold), "c" crosses 0.5
  # only at minute 6. At 9m "a" is pending, at 11m it fires; "c" is still pending at 12m.
  - interval: 30s
    input_series:
      - series: 'htsched_proxy{session="a",proxy="kink",stage="smoothed",job="htsched",instance="x"}'
        values: '0.6x40'
      - series: 'htsched_proxy{session="b",proxy="kink",stage="smoothed",job="htsched",instance="x"}'
        values: '0.4x40'
      - series: 'htsched_proxy{session="c",proxy="kink",stage="smoothed",job="htsched",instance="x"}'
        values: '0.1x11 0.9x28'
    alert_rule_test:
      - eval_time: 9m
        alertname: HTSchedKinkRegime
        exp_alerts: []
      - eval_time: 11m
        alertname: HTSchedKinkRegime
        exp_alerts:
          - exp_labels: {severity: warning, session: a, proxy: kink, stage: smoothed, job: htsched, instance: x}
            exp_annotations:
              summary: "htsched session a has been in a kink regime for 10 minutes"
              description: "The smoothed kink proxy of session a is 0.60 (>= 0.5): the optimal action is close to switching, so the schedule lowers the target-network rate ν and raises depth and budget."
      - eval_time: 17m
        alertname: HTSchedKinkRegime
        exp_alerts:
          - exp_labels: {severity: warning, session: a, proxy: kink, stage: smoothed, job: htsched, instance: x}
            exp_annotations:
              summary: "htsched session a has been in a kink regime for 10 minutes"
              description: "The smoothed kink proxy of session a is 0.60 (>= 0.5): the optimal action is close to switching, so the schedule lowers the target-network rate ν and raises depth and budget."
          - exp_labels: {severity: warning, session: c, proxy: kink, stage: smoothed, job: htsched, instance: x}
            exp_annotations:
              summary: "htsched session c has been in a kink regime for 10 minutes"
              description: "The smoothed kink proxy of session c is 0.90 (>= 0.5): the optimal action is close to switching, so the schedule lowers the target-network rate ν and raises depth and budget."

  # Drift: PL̃ at 2.0 fires after 15 minutes (not at 14); a dip below 1.0 resets the clock.
  - interval: 1m
    input_series:
      - series: 'htsched_proxy{session="a",proxy="pl",stage="smoothed"}'
        values: '2x30'
      - series: 'htsched_proxy{session="b",proxy="pl",stage="smoothed"}'
        values: '2x9 0.5 2x20'
      - series: 'htsched_proxy{session="c",proxy="pl",stage="raw"}'
        values: '5x30'
    alert_rule_test:
      - eval_time: 14m
        alertname: HTSchedDriftHigh
        exp_alerts: []
      - eval_time: 16m
        alertname: HTSchedDriftHigh
        exp_alerts:
          - exp_labels: {severity: warning, session: a, proxy: pl, stage: smoothed}
            exp_annotations:
              summary: "htsched session a: drift above 1.0 for 15 minutes"
              description: "The smoothed path-length proxy of session a is 2.00 (>= 1.0): the environment keeps moving. Check the trainer's learning curve; the schedule is adapting η and λ."
      - eval_time: 26m
        alertname: HTSchedDriftHigh
        exp_alerts:
          - exp_labels: {severity: warning, session: a, proxy: pl, stage: smoothed}
            exp_annotations:
              summary: "htsched session a: drift above 1.0 for 15 minutes"
              description: "The smoothed path-length proxy of session a is 2.00 (>= 1.0): the environment keeps moving. Check the trainer's learning curve; the schedule is adapting η and λ."
          - exp_labels: {severity: warning, session: b, proxy: pl, stage: smoothed}
            exp_annotations:
              summary: "htsched session b: drift above 1.0 for 15 minutes"
              description: "The smoothed path-length proxy of session b is 2.00 (>= 1.0): the environment keeps moving. Check the trainer's learning curve; the schedule is adapting η and λ."

  # Stalled: "live" sends 100 transitions per 15 s scrape throughout; "stopped" sends until
  # minute 5 and then nothing; "deleted" stops at minute 5 and its series goes away at minute 8.
  # "stopped" fires about 11 minutes after its last transition (not at 15m, yes at 17m).
  - interval: 15s
    input_series:
      - series: 'htsched_transitions_total{session="live"}'
        values: '0+100x120'
      - series: 'htsched_transitions_total{session="stopped"}'
        values: '0+100x20 2000x100'
      - series: 'htsched_transitions_total{session="deleted"}'
        values: '0+100x20 2000x11'
    alert_rule_test:
      - eval_time: 15m
        alertname: HTSchedSessionStalled
        exp_alerts: []
      - eval_time: 17m
        alertname: HTSchedSessionStalled
        exp_alerts:
          - exp_labels: {severity: warning, session: stopped}
            exp_annotations:
              summary: "htsched session stopped stopped sending transitions"
              description: "Session stopped has accepted no transitions for about 10 minutes. Its trainer may have crashed or lost its connection; delete the session if it is finished (DELETE /v1/sessions/stopped)."

  # Down: one failed scrape is not an alert, a minute of them is.
  - interval: 15s
    input_series:
      - series: 'up{job="htsched",instance="htsched:8080"}'
        values: '1x10 0x10'
      - series: 'up{job="other",instance="x:1"}'
        values: '0x20'
    alert_rule_test:
      - eval_time: 2m45s
        alertname: HTSchedDown
        exp_alerts: []
      - eval_time: 4m45s
        alertname: HTSchedDown
        exp_alerts:
          - exp_labels: {severity: critical, job: htsched, instance: "htsched:8080"}
            exp_annotations:
              summary: "htsched (htsched:8080) is not answering Prometheus scrapes"
              description: "Scrapes of htsched:8080 have failed for 1 minute: no drift proxies, schedules or session alerts are being recorded."

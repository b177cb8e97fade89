# Prometheus alerting rules for htsched (metric names: src/metrics.rs, SPEC §1.7).
# Loaded by deploy/prometheus.yml (`rule_files`); checked by deploy/test_prometheus.sh.
#
# Parameters: every threshold is the number after the comparison in `expr`, every duration is
# the rule's `for:` (how long the condition must hold, at every evaluation, before the alert
# fires; until then it is `pending`). Change them here; the comments give the meaning of each.
#
# All session alerts carry the `session` label. They need per-session series
# (`[metrics] per_session = true`, the default); without them only HTSchedDown can fire.
# There is no regime metric: the kink alert is the proxy behind the `kink`/`length+kink`
# regimes (the default `regime_kink` is 0.5, the same threshold as below).
groups:
  - name: htsched
    rules:
      # A sustained kink regime: the smoothed kink indicator (an EMA of 1{gap <= ε_gap}, in
      # [0, 1]) has stayed at or above 0.5 — at least half of the recent ticks saw a near-tie
      # between the best two actions. Threshold 0.5; duration `for: 10m`.
      - alert: HTSchedKinkRegime
        expr: htsched_proxy{proxy="kink",stage="smoothed"} >= 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "htsched session {{ $labels.session }} has been in a kink regime for 10 minutes"
          description: >-
            The smoothed kink proxy of session {{ $labels.session }} is
            {{ $value | printf "%.2f" }} (>= 0.5): the optimal action is close to switching,
            so the schedule lowers the target-network rate ν and raises depth and budget.

      # Sustained drift: the smoothed path-length proxy PL̃ has stayed at or above 1.0.
      # Units: with the `robust` preset (or any `normalize = "warmup"`) PL̃ is dimensionless,
      # max(0, PL/m − 1) with m the stationary level seen during warm-up, so 1.0 means "the
      # environment moves at least twice as fast as the stationary noise floor". With the
      # `paper` preset (no normalisation) PL̃ is in reward units and its noise floor is far from
      # 0; pick a threshold from your own stationary runs. PL̃ is clipped to `clip_max` (10).
      # Threshold 1.0; duration `for: 15m`.
      - alert: HTSchedDriftHigh
        expr: htsched_proxy{proxy="pl",stage="smoothed"} >= 1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "htsched session {{ $labels.session }}: drift above 1.0 for 15 minutes"
          description: >-
            The smoothed path-length proxy of session {{ $labels.session }} is
            {{ $value | printf "%.2f" }} (>= 1.0): the environment keeps moving. Check the
            trainer's learning curve; the schedule is adapting η and λ.
      # A drift-signal series (e.g. htsched_proxy{proxy="drift_z"}) does not exist in
      # src/metrics.rs today. Once it does, add a rule of the same shape here, e.g.
      #   expr: htsched_proxy{proxy="drift_z",stage="smoothed"} >= 3   for: 15m

      # A session that stopped sending: its transitions counter did not increase over the last
      # minute, at every evaluation for 10 minutes (so ~11 minutes without a transition). Only
      # sessions whose series exists are watched: a session that never sent a transition has no
      # counter yet, and a deleted session's series are removed (the alert then resolves).
      # Window `[1m]` (keep it >= 4 scrape intervals); duration `for: 10m`.
      - alert: HTSchedSessionStalled
        expr: increase(htsched_transitions_total[1m]) == 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "htsched session {{ $labels.session }} stopped sending transitions"
          description: >-
            Session {{ $labels.session }} has accepted no transitions for about 10 minutes.
            Its trainer may have crashed or lost its connection; delete the session if it is
            finished (DELETE /v1/sessions/{{ $labels.session }}).

      # The service itself is not scraped: every session alert above goes silent with it, so
      # watch this one too. `job` must match the scrape job name in prometheus.yml.
      # Duration `for: 1m`.
      - alert: HTSchedDown
        expr: up{job="htsched"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "htsched ({{ $labels.instance }}) is not answering Prometheus scrapes"
          description: >-
            Scrapes of {{ $labels.instance }} have failed for 1 minute: no drift proxies,
            schedules or session alerts are being recorded.

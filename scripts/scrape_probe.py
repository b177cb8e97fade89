#!/usr/bin/env python3
"""10,000 sessions, two scrapers of /metrics in a loop, and /healthz latency meanwhile.

    python3 scripts/scrape_probe.py target/release/htsched PORT

Starts the binary on 127.0.0.1:PORT, creates the sessions, measures /healthz every 5 ms quiet
and then while two threads scrape /metrics back to back; prints the scrape size and time and
the /healthz p50/p99 of both phases. Not a test: a measurement for the README.
"""
import http.client, json, subprocess, sys, threading, time, socket, statistics

binary = sys.argv[1]
port = int(sys.argv[2])
proc = subprocess.Popen([binary, "serve", "--bind", f"127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
try:
    for _ in range(100):
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close(); break
        except OSError:
            time.sleep(0.1)
    c = http.client.HTTPConnection("127.0.0.1", port)
    body = json.dumps({"config": {"w1": 100, "w2": 200, "h": 100}})
    for i in range(10000):
        c.request("POST", "/v1/sessions", body, {"content-type": "application/json"}); r = c.getresponse(); r.read()
        assert r.status == 201, r.status
    def probe(n):
        cc = http.client.HTTPConnection("127.0.0.1", port); out = []
        for _ in range(n):
            t = time.perf_counter(); cc.request("GET", "/healthz"); cc.getresponse().read(); out.append((time.perf_counter() - t) * 1e3)
            time.sleep(0.005)
        return out
    quiet = probe(200)
    stop = False; sizes = []
    def scraper():
        cc = http.client.HTTPConnection("127.0.0.1", port)
        while not stop:
            t = time.perf_counter(); cc.request("GET", "/metrics"); d = cc.getresponse().read(); sizes.append((len(d), time.perf_counter() - t))
    ts = [threading.Thread(target=scraper) for _ in range(2)]
    [t.start() for t in ts]
    time.sleep(1)
    loaded = probe(200)
    stop = True; [t.join() for t in ts]
    q = lambda xs, p: sorted(xs)[int(p * (len(xs) - 1))]
    print(f"scrape {sizes[-1][0]/2**20:.1f} MiB, median scrape {statistics.median(s for _, s in sizes)*1e3:.0f} ms over {len(sizes)} scrapes")
    print(f"/healthz quiet p50 {q(quiet,.5):.2f} ms p99 {q(quiet,.99):.2f} ms; with 2 scrapers p50 {q(loaded,.5):.2f} ms p99 {q(loaded,.99):.2f} ms")
finally:
    proc.terminate(); proc.wait()

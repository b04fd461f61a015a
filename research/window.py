#!/usr/bin/env python3
"""Training success / safety of a run's episodes in windows of 100: research/window.py RUN_DIR"""
import csv, sys
r = list(csv.DictReader(open(f"{sys.argv[1]}/metrics/episodes.csv")))
w = int(sys.argv[2]) if len(sys.argv) > 2 else 100
for i in range(0, len(r), w):
    c = r[i:i + w]
    s = sum(float(x["success_rate"]) for x in c) / len(c) * 100
    f = sum(float(x["safety_rate"]) for x in c) / len(c) * 100
    d = sum(float(x["final_distance_m"]) for x in c) / len(c)
    print(f"ep {i+1:5d}-{i+len(c):5d} steps {c[-1]['env_steps_total']:>7} v {c[-1]['policy_version']:>7} "
          f"success {s:5.1f}% safety {f:5.1f}% final d {d:.3f} m")

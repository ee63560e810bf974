"""The fixed-reference detector with its first reference at ī − 1 (lag 1) and at ī (lag 0), arm none.

Usage (docs/benchmark/README.md, stage 2):
    PYTHONPATH=. python docs/benchmark/fixed_reference_lag.py pendulum-actuator-fault 0,1,2,3,4,5,6,7,8,9

Prints, per lag and seed, the tests, the degenerate ones (effective sample size < 2), the alarms,
the reference iterations, then a SUMMARY line per lag (torchrl_nsd.experiments.benchmark.metrics).
"""
import sys, time, torch
from torchrl_nsd.engines import SeedBatchedRunner
from torchrl_nsd.envs.parameter_drift import EnvParameterDrift
from torchrl_nsd.experiments.benchmark import benchmark_scenarios
from torchrl_nsd.experiments.benchmark.observers import EnvParameterSchedule, NoAdaptation
from torchrl_nsd.experiments.benchmark.reference import FixedReferenceObserver
torch.set_num_threads(1)
sc = benchmark_scenarios()[sys.argv[1]]
seeds = [int(s) for s in sys.argv[2].split(",")]
t0 = time.perf_counter()
obs = [FixedReferenceObserver(name="lag1", lag=1), FixedReferenceObserver(name="lag0", lag=0)]
env = [EnvParameterSchedule(EnvParameterDrift(sc.target, sc.schedule()))] if sc.target == "max_torque" else []
runner = SeedBatchedRunner(sc.nsd_config(), seeds, observers=env + [NoAdaptation()] + obs)
if sc.target == "observation" and not sc.config_ramp:
    runner.drift[0].schedule = sc.schedule()
runner.run()
for o in obs:
    for j, s in enumerate(seeds):
        tests = [h for h in o.schedules[j].history if h.role == "test" and h.ess is not None]
        deg = sum(bool(h.degenerate) for h in tests)
        print(sc.name, o.name, "seed", s, "tests", len(tests), "degenerate", deg, "min ess %.1f" % min(h.ess for h in tests),
              "alarms", o.alarms()[j], "refs", o.reference_iterations[j])
print("seconds %.0f" % (time.perf_counter() - t0))
from torchrl_nsd.experiments.benchmark.metrics import score_alarms
for o in obs:
    rows = score_alarms(o.alarms(), changes=sc.changes, activation=sc.activation, iterations=sc.iterations, horizon=50)
    deg = sum(sum(bool(h.degenerate) for h in s.history if h.role == "test" and h.ess is not None) for s in o.schedules)
    tot = sum(sum(1 for h in s.history if h.role == "test" and h.ess is not None) for s in o.schedules)
    print("SUMMARY", sc.name, o.name, rows, "degenerate tests %d of %d" % (deg, tot))

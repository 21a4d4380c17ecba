# On PYTHONPATH only while bench/suite_time.py runs the suite: every Python process the tests start
# counts its XLA compilations (compile_probe.py) and writes them when it exits.
import compile_probe

if compile_probe.install():
    compile_probe.write_totals_at_exit()

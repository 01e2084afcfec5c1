"""Test-session setup shared by every test directory."""

import signal

# A shell that starts a job in the background without job control (`nohup ... &`, some CI
# runners) leaves SIGINT ignored, and an ignored signal stays ignored in every child process:
# the tests that send Ctrl-C to a `safemeta train` subprocess (tests/experiments/
# test_resume_faults.py, docs/tutorials/resume.md) would then see it run to the end. A caught
# signal is reset to its default on exec, so catching it here gives the children Python's usual
# KeyboardInterrupt whatever launched the tests. (Measured: under `nohup bash -c ... &` the
# three Ctrl-C tests failed with exit 0; they pass in a terminal.)
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

"""The fork server's preload (bench.runtime.forkserver): imported there only, it imports the jobs' modules.

A module that fails to import is left out (the job that needs it imports it again and reports its
error, as it would in a spawned worker); the server, and every worker forked from it, goes on.
"""

from uwbench.bench.runtime.forkserver import JOB_MODULES, load_modules

load_modules(JOB_MODULES)

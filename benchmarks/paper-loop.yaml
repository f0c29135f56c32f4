# Algorithm 1 (issue 14): the paper's schedule and rollouts, for benchmarks whose committed results predate
# the adaptive default (read by common.PAPER_LOOP and passed as --config by bench_pixels).
loop: {schedule: paper, rollout_checks: every}

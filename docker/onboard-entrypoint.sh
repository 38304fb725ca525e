#!/bin/sh
# The onboard image's entrypoint. The loop takes SCHED_FIFO, which needs CAP_SYS_NICE; the image
# runs as a user, so python-rt (a copy of the interpreter) carries it as a file capability. The
# kernel refuses to run such a file where the container's bounding set lacks the capability
# (compose grants it: cap_add SYS_NICE), so there the plain interpreter runs and the loop logs
# that it stays at normal priority.
bounding=$(sed -n 's/^CapBnd:[[:space:]]*//p' /proc/self/status)
if [ $((0x$bounding >> 23 & 1)) -eq 1 ]; then  # 23: CAP_SYS_NICE
  exec python-rt -m flyinghand.onboard.cli "$@"
fi
exec python -m flyinghand.onboard.cli "$@"

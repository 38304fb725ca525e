"""Records into a dataset until killed: two kept episodes, then a third left open (the SIGKILL
test kills this process while it records)."""

import sys
import time

from flyinghand.groundstation.dataset.writer import DatasetWriter
from test_dataset import CAMS, VECS, frame_values, image

w = DatasetWriter(sys.argv[1], fps=50, vectors=VECS, videos=CAMS)
for ep in range(2):
    rec = w.start_episode("pick_and_place")
    for i in range(40):
        rec.add_frame(frame_values(ep, i), {c.key: image(ep, i) for c in CAMS})
    rec.keep(success=True)
rec = w.start_episode("pick_and_place")
print("recording", flush=True)
i = 0
while True:  # bounded by the test's kill (and by this limit, if the test dies first)
    rec.add_frame(frame_values(2, i), {c.key: image(2, i) for c in CAMS})
    i += 1
    time.sleep(0.01)
    if i > 6000:
        sys.exit(1)

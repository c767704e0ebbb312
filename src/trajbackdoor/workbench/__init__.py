"""The inspection workbench: the scenes behind a defense's scores or an evaluation's predictions, as a static page.

The paper's clustering defense assumes that a person looking at a sample can tell a poisoned one.
The workbench lets a person do that looking and measures it:

- :mod:`~trajbackdoor.workbench.sources` reads a defense's output folder or an evaluation folder into a
  typed :class:`~trajbackdoor.workbench.payload.WorkbenchPayload` (the scenes, in the target's frame);
- :mod:`~trajbackdoor.workbench.episodes` reads a closed-loop episode folder or grid for a replay (vehicles,
  the target's predicted path, the ego's speed, lanes of the network, over time);
- :mod:`~trajbackdoor.workbench.page` writes the payload as a self-contained page (HTML, plain JS that
  draws SVG, data chunks loaded on demand) that opens from disk;
- :mod:`~trajbackdoor.workbench.marks` scores the marks a person exported from the page against the
  poisoned dataset's manifest (precision, recall, samples looked at, against the clustering budget);
- :mod:`~trajbackdoor.workbench.browser` drives a headless Chromium over the DevTools pipe (tests,
  bench, screenshots).
"""

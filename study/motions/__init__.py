"""Reference motions: the clip file formats (``io``), a robot's corpus of clips and its windows
(``corpus``), retargeting between robots (``retarget``), the embedded synthetic clips (``synthetic``)
and the held-out selection rule (``heldout``)."""

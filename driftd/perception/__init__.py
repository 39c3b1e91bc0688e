"""What the D435i's frames say: the anchor detector (``anchor``), its calibration from captured frames
(``calibrate``) and the frozen-frame check (``frozen``)."""

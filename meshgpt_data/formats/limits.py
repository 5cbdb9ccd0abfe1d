"""The dataset limits both command lines show as defaults, in a module that imports nothing (so
that ``meshgpt-data --help`` loads no numpy)."""

#: The paper's face limit: a model is kept when its selected variant has at most this many faces
#: (``decimate --max-faces``, ``tokenize --max-faces``; the GPT's face positions).
MAX_FACES = 800

"""How the default model is made: ``python -m recipes.default.recipe`` (the CLI, ``recipe``), the steps of
``all`` and ``sweep`` (``pipeline``), the steps from the shipped model (``extend``), their building blocks
(``stages``) and the working root they share (``context``). docs/training.md describes the method."""

"""The paper's experiments: Guess a Number (Tables 1–2) and drifting control tasks (Table 4, Figure 1)."""

env:
  game: coinrun
model:
  critic: baseline

env:
  game: fruitbot
model:
  critic: baseline

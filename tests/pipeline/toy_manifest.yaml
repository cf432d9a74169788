default: small
datasets:
  small:
    kind: toy
    shapes: {a: 10, b: 20, c: 30}

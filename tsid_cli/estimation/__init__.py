"""Parameter estimation: output-error maximum likelihood (`oem`), equation-error least squares
(`lesq`) and stepwise regression (`swr`), their statistics (`stats`), measured aerodynamic
coefficients for the aircraft family (`coeffs`), and the bridge to compiled models (`problem`).
"""

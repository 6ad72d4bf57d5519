"""vismem.export"""

# Covariance floors fitted on four validation blocks and checked on the fifth, constant or
# scaled by the squared view distance (dmin: its lower clamp), on the harder validation (0.3),
# without it (0) and both pooled; then fitted on one protocol and checked on the other.
# Floor-only models (no normal equations), the REFINED answers of the grid rule (300 / 50).
import json, numpy as np
CHI=12.5916
def load(h):
    d=[c for c in json.load(open(f'near-far/cases-hard{h}.json')) if c['kind']=='validation' and c['inliers']>=300 and c['first_inliers']>=50]
    return d
def arr(d):
    return np.array([c['local'] for c in d]), np.array([c['view_m'] for c in d]), np.array([c['fold'] for c in d])
def fit(E,V,shape,dist,dmin):
    w = np.maximum(V,dmin)**2 if dist else np.ones(len(V))
    M = (E[:,:,None]*E[:,None,:] / w[:,None,None]).mean(0)
    if shape=='diag': M=np.diag(np.diag(M))
    return M
def cover(E,V,M,k,dist,dmin):
    w = np.maximum(V,dmin)**2 if dist else np.ones(len(V))
    ins=[]; z=[]
    for e,wi in zip(E,w):
        C=M*k*wi
        ins.append(e@np.linalg.solve(C,e)<CHI); z.append(e**2/np.diag(C))
    return np.mean(ins), np.sqrt(np.mean(z,0))
for hs in [['0.3'],['0'],['0.3','0']]:
    data=[(h,arr(load(h))) for h in hs]
    print('== fit/check on', hs, 'n', sum(len(x[1][0]) for x in data))
    for shape in ['full','diag']:
      for dist,dmin in [(False,0),(True,0.05),(True,0.15)]:
        best=None
        for k in [1,1.5,2,3,4,6,8,12,16]:
            ins=0;n=0;per=[]
            for h,(E,V,F) in data:
                for f in range(5):
                    # fit on all other blocks of all protocols (a block's own frames out of every protocol)
                    Ef=np.concatenate([x[1][0][x[1][2]!=f] for x in data]); Vf=np.concatenate([x[1][1][x[1][2]!=f] for x in data])
                    M=fit(Ef,Vf,shape,dist,dmin)
                    c,_=cover(E[F==f],V[F==f],M,k,dist,dmin); per.append(c); ins+=c*(F==f).sum(); n+=(F==f).sum()
            pooled=ins/n
            if best is None or abs(pooled-.95)<abs(best[1]-.95): best=(k,pooled,per)
        print(f'  {shape} dist={dist} dmin={dmin}: k {best[0]} pooled {best[1]*100:.1f}% blocks', ' '.join(f'{p*100:.0f}' for p in best[2]))
print('== fit on 0.3 (all blocks), check on 0 (and vice versa)')
A=arr(load('0.3')); B=arr(load('0'))
for (fa,ca,name) in [(A,B,'fit 0.3 -> check 0'),(B,A,'fit 0 -> check 0.3')]:
  for shape in ['full','diag']:
    for dist in [False,True]:
        for k in [1.5,2,3,4]:
            M=fit(fa[0],fa[1],shape,dist,0.05)
            c,z=cover(ca[0],ca[1],M,k,dist,0.05)
            c0,_=cover(fa[0],fa[1],M,k,dist,0.05)
            print(f'  {name} {shape} dist={dist} k {k}: self {c0*100:.1f}% other {c*100:.1f}% zrms {z.round(2)}')
